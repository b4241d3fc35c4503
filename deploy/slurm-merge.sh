#!/bin/bash
# After every task of deploy/slurm-shards.sh succeeded (submit with --dependency=afterok:JOBID):
# check and merge the shards, then run the rest of the pipeline on the whole dataset.
#SBATCH --job-name=fovea-merge
#SBATCH --cpus-per-task=8
#SBATCH --mem=16G
#SBATCH --time=24:00:00
#SBATCH --output=logs/fovea-merge-%j.log
set -euo pipefail
pipeline=${1:?usage: sbatch deploy/slurm-merge.sh PIPELINE.yaml [OUT]}
out=${2:-.}
fovea merge "$pipeline" --out "$out"
fovea run "$pipeline" --out "$out" -S threads="${SLURM_CPUS_PER_TASK}"
