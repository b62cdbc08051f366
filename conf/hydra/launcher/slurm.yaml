# SLURM sweeps via submitit: python train.py -m hydra/launcher=slurm seed=0,1,2 (pip install -e ".[slurm]")
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j   # job logs live under the sweep dir
timeout_min: 60         # min per job
cpus_per_task: 2        # CPU cores per job
gpus_per_node: null     # GPUs per node (with device=cuda)
tasks_per_node: 1
mem_gb: 8               # GiB per job
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
partition: null         # SLURM partition
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: null
mem_per_gpu: null
mem_per_cpu: null
account: null
signal_delay_s: 120
max_num_timeout: 0
additional_parameters: {}
array_parallelism: 256
setup: null
