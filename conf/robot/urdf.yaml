name: ???               # path of a .urdf file (actuator YAML beside it, same stem): robot=urdf robot.name=/path/arm.urdf
locked: {}              # joints welded at a position (rad or m)
active: null            # list of driven joints, null = all
locked_at: 0.0          # rad, position of the joints not in `active`
