# Local parallel sweeps: python train.py -m hydra/launcher=joblib seed=0,1 (pip install -e ".[sweep]")
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2               # parallel jobs (processes)
backend: null           # joblib backend, null = loky
prefer: processes       # processes or threads
require: null
verbose: 0
timeout: null           # s per job, null = none
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
