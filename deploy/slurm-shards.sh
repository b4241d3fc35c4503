#!/bin/bash
# The simulate and render stages of a pipeline as a Slurm job array, one shard per task, on a
# file system all nodes share. Submit from the repository root (see docs/scale-out.md):
#   jobid=$(sbatch --parsable deploy/slurm-shards.sh pipelines/quick.yaml)
#   sbatch --dependency=afterok:$jobid deploy/slurm-merge.sh pipelines/quick.yaml
#SBATCH --job-name=fovea-shards
#SBATCH --array=0-7            # N = 8 tasks, shards 0..7
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=04:00:00
#SBATCH --requeue              # a preempted task reruns; its shard resumes where it stopped
#SBATCH --output=logs/fovea-shard-%A_%a.log
set -euo pipefail
pipeline=${1:?usage: sbatch deploy/slurm-shards.sh PIPELINE.yaml [OUT]}
out=${2:-.}
fovea run "$pipeline" --out "$out" \
  --shard "${SLURM_ARRAY_TASK_ID}/${SLURM_ARRAY_TASK_COUNT}" \
  -S threads="${SLURM_CPUS_PER_TASK}"
