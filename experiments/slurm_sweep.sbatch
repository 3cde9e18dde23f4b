#!/usr/bin/env bash
# One cell of a sweep per SLURM array task, for clusters without submitit (with it, prefer
# `python -m experiments.beta_sweep --launcher slurm ...`). Submit from the checkout:
#
#   sbatch --array=0-4 --partition=gpu experiments/slurm_sweep.sbatch beta_sweep paper teacher_checkpoint=workdir/hopenet teacher_store=workdir/xi_store
#
# Arguments: the sweep (alpha_sweep, beta_sweep, severity_sweep), the preset, then any --set overrides.
# Task i runs the i-th cell; the shared stages (datasets, teacher, store) are built once under locks
# (the other tasks wait for them), and each task writes the tables of what is finished, so the last
# one writes them complete. Rerun the same command to resume what a preemption interrupted.
#SBATCH --job-name=hpe-sweep
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=16
#SBATCH --mem=64G
#SBATCH --time=24:00:00
#SBATCH --output=slurm-%A_%a.out
#SBATCH --signal=TERM@120
set -euo pipefail

sweep="${1:?usage: sbatch --array=0-N experiments/slurm_sweep.sbatch SWEEP PRESET [KEY=VALUE ...]}"
preset="${2:-paper}"
shift 2 || true

cd "${SLURM_SUBMIT_DIR:-.}"
# shellcheck source=/dev/null
source .venv/bin/activate
export HPE_DATA_DIR="${HPE_DATA_DIR:-$PWD/workdir/tfds}"   # built datasets (shared disk)
export HPE_MANUAL_DIR="${HPE_MANUAL_DIR:-$HOME/datasets}"  # the downloads the builders read

mapfile -t cells < <(python -m experiments.cells "$sweep")
task="${SLURM_ARRAY_TASK_ID:-0}"
if (( task >= ${#cells[@]} )); then
  echo "array task $task: $sweep has only ${#cells[@]} cells (${cells[*]})" >&2
  exit 2
fi

overrides=()
if (( $# > 0 )); then overrides=(--set "$@"); fi
exec python -m "experiments.$sweep" --preset "$preset" --only "${cells[$task]}" --no-progress "${overrides[@]}"
