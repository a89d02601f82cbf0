#!/bin/bash
# DECAMP fine-tuning of one seed on SLURM (docs/gpu.md, "Several nodes"), from the pre-trained
# encoder (INIT=pretrained, the default: needs models/s$SEED/pretrain.pt) or from scratch
# (INIT=scratch, the baseline): one task per node; stages/train.py runs torchrun there with
# one rank per GPU (NCCL). Submit from the repository root:
#   sbatch slurm/finetune.sbatch
#   INIT=scratch sbatch slurm/finetune.sbatch
# The command is dvc.yaml's finetune-$INIT stage for $SEED (tests/test_slurm.py holds them
# equal), so `dvc commit -f finetune-$INIT@$SEED` records its outputs afterwards.
#
# Preemption and the time limit: --requeue puts a preempted job back in the queue, and 5 min
# before the time limit SLURM sends USR1, which requeues it. Either way the run resumes from
# checkpoints/s$SEED/finetune-$INIT/last.pt with the same nodes and GPUs.
#SBATCH --job-name=decamp-finetune
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --time=12:00:00
#SBATCH --requeue
#SBATCH --signal=B:USR1@300
#SBATCH --open-mode=append
#SBATCH --output=decamp-%x-%j.out
set -euo pipefail

SEED=${SEED:-0}
INIT=${INIT:-pretrained}
PYTHON=${PYTHON:-.venv/bin/python}
case "$INIT" in
  pretrained) FROM="--pretrained models/s$SEED/pretrain.pt" ;;
  scratch) FROM="" ;;
  *) echo "INIT=$INIT: expected pretrained or scratch" >&2; exit 2 ;;
esac
export NNODES=$SLURM_NNODES MASTER_PORT=${MASTER_PORT:-29500}
# The first host is the master. No `| head`: under pipefail, head closing the pipe early would
# end the job with SIGPIPE (exit 141) when the host list is longer than one read.
readarray -t HOSTS < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
MASTER_ADDR=${HOSTS[0]}
export MASTER_ADDR SEED INIT FROM PYTHON
echo "decamp-finetune: $INIT, seed $SEED on $NNODES nodes (master $MASTER_ADDR:$MASTER_PORT)," \
  "restart ${SLURM_RESTART_COUNT:-0}"

requeue() {
  echo "decamp-finetune: USR1 (time limit near): requeueing job $SLURM_JOB_ID"
  scontrol requeue "$SLURM_JOB_ID"
}
trap requeue USR1

# srun in the background and `wait`, so that bash runs the trap as soon as USR1 arrives.
# $FROM is split into its two words on purpose.
srun --kill-on-bad-exit=1 bash -c 'NODE_RANK=$SLURM_NODEID exec "$PYTHON" stages/train.py \
  finetune --init "$INIT" --seed "$SEED" --no-progress $FROM \
  --scenes "data/s$SEED/scenes/train" --val "data/s$SEED/scenes/val" \
  --checkpoints "checkpoints/s$SEED/finetune-$INIT" --live "dvclive/s$SEED/finetune-$INIT" \
  --out "models/s$SEED/finetune-$INIT.pt" --metrics "metrics/seeds/s$SEED/finetune-$INIT.json"' &
wait $!
