name: puma560           # built-in: Corke & Armstrong-Helouvry (1994) parameters
locked: {}              # joints welded at a position (rad or m)
active: null            # list of driven joints, null = all
locked_at: 0.0          # rad, position of the joints not in `active`
