"""The cell names of a sweep, one per line (``experiments/slurm_sweep.sbatch`` maps array tasks to them).

python -m experiments.cells beta_sweep
"""

import importlib
import sys


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m experiments.cells SWEEP (alpha_sweep, beta_sweep, severity_sweep)", file=sys.stderr)
        return 2
    try:
        sweep = importlib.import_module(f"experiments.{args[0]}").SWEEP
    except (ModuleNotFoundError, AttributeError):
        print(f"error: no sweep named {args[0]!r} (alpha_sweep, beta_sweep, severity_sweep)", file=sys.stderr)
        return 2
    print("\n".join(c.name for c in sweep.cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
