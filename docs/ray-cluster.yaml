# A Ray cluster for `galilai bench run --executor ray`, started with the Ray cluster launcher:
#
#   pip install "ray[default]==2.61.0"          # on the machine you run `ray up` from (the launcher)
#   ray up docs/ray-cluster.yaml                 # from a checkout of this repository: it is copied to every node
#   ray exec docs/ray-cluster.yaml --tmux \
#       "~/galilai-venv/bin/galilai bench run hopper-gravity-mass --out ~/runs/hopper --executor ray --address auto"
#   ray rsync_down docs/ray-cluster.yaml ~/runs/hopper ./runs/hopper   # the results store, when it is done
#   ray down docs/ray-cluster.yaml
#
# The driver (`galilai bench run`) runs on the head node and owns the results store
# (~/runs/hopper/results.db there); workers compute cells and send the rows back to it.
# This file uses machines you already have (the "local" provider: SSH access to each); for a
# cloud, replace `provider` and give each node type a `node_config` (see Ray's cluster launcher docs).
cluster_name: galilai

provider:
    type: local
    head_ip: 10.0.0.10                   # replace with your machines
    worker_ips: [10.0.0.11, 10.0.0.12]

auth:
    ssh_user: ubuntu
    # ssh_private_key: ~/.ssh/id_rsa

min_workers: 2                           # every machine in worker_ips, all the time
max_workers: 2

# The checkout `ray up` runs from, copied to the same path on every node, so that every node
# installs the very same version of the package as the driver.
file_mounts:
    "~/galilai": "."
rsync_exclude:
    - "**/.git"
    - "**/.venv"
    - "**/runs"

# Run on every node, head and workers alike: one virtual environment with the CPU build of torch
# first (a plain `torch` requirement would pull a multi-GB CUDA build), then the package with its
# `ray` extra (add `manipulation` for the TriFinger sweeps) and the launcher's own Ray pinned to
# the same version on every node (Ray refuses nodes whose Ray or Python version differs).
setup_commands:
    - python3 -m venv ~/galilai-venv
    - ~/galilai-venv/bin/pip install -q --upgrade pip
    - ~/galilai-venv/bin/python -c "import torch" 2>/dev/null || ~/galilai-venv/bin/pip install -q torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
    - ~/galilai-venv/bin/pip install -q "$HOME/galilai[ray]" "ray[default]==2.61.0"

# The head's CPUs run cells too; keep one for the driver, which commits every row to the store.
head_start_ray_commands:
    - ~/galilai-venv/bin/ray stop
    - ~/galilai-venv/bin/ray start --head --port=6379 --num-cpus=$(($(nproc) - 1)) --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats

worker_start_ray_commands:
    - ~/galilai-venv/bin/ray stop
    - ~/galilai-venv/bin/ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
