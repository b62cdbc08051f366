# @package _global_
# The paper's simulations (cases 1-3): two_link, Table 2 servo plant, case 1 scenario (the defaults).
experiment_name: paper_simulation  # names the run dir
