#!/bin/bash
# DECAMP pre-training of one seed on SLURM (docs/gpu.md, "Several nodes"): one task per node;
# stages/train.py runs torchrun there with one rank per GPU (NCCL). Submit from the repository
# root once the data stages are done (dvc repro mask@0 transform@0-val):
#   sbatch slurm/pretrain.sbatch                 # seed 0, 2 nodes x 8 GPUs
#   SEED=1 sbatch --nodes=4 slurm/pretrain.sbatch
# The command is dvc.yaml's pretrain stage for $SEED (tests/test_slurm.py holds them equal), so
# `dvc commit -f pretrain@$SEED` records its outputs afterwards.
#
# Preemption and the time limit: --requeue puts a preempted job back in the queue, and 5 min
# before the time limit SLURM sends USR1, which requeues it. Either way the run resumes from
# checkpoints/s$SEED/pretrain/last.pt (the last finished epoch) with the same nodes and GPUs;
# another world size is refused with an error naming both (or --restart starts over).
#SBATCH --job-name=decamp-pretrain
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --signal=B:USR1@300
#SBATCH --open-mode=append
#SBATCH --output=decamp-%x-%j.out
set -euo pipefail

SEED=${SEED:-0}
PYTHON=${PYTHON:-.venv/bin/python}
export NNODES=$SLURM_NNODES MASTER_PORT=${MASTER_PORT:-29500}
# The first host is the master. No `| head`: under pipefail, head closing the pipe early would
# end the job with SIGPIPE (exit 141) when the host list is longer than one read.
readarray -t HOSTS < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
MASTER_ADDR=${HOSTS[0]}
export MASTER_ADDR SEED PYTHON
echo "decamp-pretrain: seed $SEED on $NNODES nodes (master $MASTER_ADDR:$MASTER_PORT)," \
  "restart ${SLURM_RESTART_COUNT:-0}"

requeue() {
  echo "decamp-pretrain: USR1 (time limit near): requeueing job $SLURM_JOB_ID"
  scontrol requeue "$SLURM_JOB_ID"
}
trap requeue USR1

# srun in the background and `wait`, so that bash runs the trap as soon as USR1 arrives.
srun --kill-on-bad-exit=1 bash -c 'NODE_RANK=$SLURM_NODEID exec "$PYTHON" stages/train.py \
  pretrain --seed "$SEED" --no-progress --scenes "data/s$SEED/scenes/train" \
  --masks "data/s$SEED/masks" --val "data/s$SEED/scenes/val" \
  --checkpoints "checkpoints/s$SEED/pretrain" --live "dvclive/s$SEED/pretrain" \
  --out "models/s$SEED/pretrain.pt" --metrics "metrics/seeds/s$SEED/pretrain.json"' &
wait $!
