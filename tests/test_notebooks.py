"""The notebooks: stored without outputs, parameters first, and every one runs top to bottom on smoke
sweeps produced here (alpha_sweep and beta_sweep on a subset of cells, severity_sweep whole)."""

import os
import subprocess
import sys
import time
from pathlib import Path

import nbformat
import pytest

pytestmark = pytest.mark.slow  # the fast tier (pytest -m "not slow") leaves these out

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = ("01_results", "02_latent_space", "03_occlusion_severity", "04_predictions")
SWEEPS = (  # the cells the notebooks read (beta_sweep and severity_sweep also train their teacher)
    ("alpha_sweep", ["--only", "alpha_1", "alpha_2"]),
    ("beta_sweep", ["--only", "beta_0", "beta_0.999"]),
    ("severity_sweep", []),
)
# What each executed notebook must show: text in its outputs and at least this many figures.
EXPECTED = {
    "01_results": (
        [
            "| α = 1 |",
            "| β = 0.999 |",
            "Teacher (trained here on clean faces)",
            "delta_mean",
            "| run | epoch 1 | last epoch change % |",
        ],
        8,
    ),
    "02_latent_space": (["student_occ_vs_teacher_clean", "| student, occluded | 96 |"], 1),
    "03_occlusion_severity": (
        [
            "L6 (",
            "LSR (β = 0.999)",
            "| Teacher (trained here on clean faces) | 6 |",
            "rho_entropy",
            "| LSR (β = 0.999) | L6 |",
        ],
        3,
    ),
    "04_predictions": (["worst 8 occluded errors", "| beta_0.999 | 32 |"], 2),
}
N_IMAGES = {"02_latent_space": "96", "04_predictions": "32"}


def read(name):
    return nbformat.read(REPO / "notebooks" / f"{name}.ipynb", as_version=4)


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_stored_without_outputs_and_starts_with_parameters(name):
    nb = read(name)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    for i, cell in enumerate(code):
        assert cell.outputs == [] and cell.execution_count is None, f"{name}: code cell {i} stored with outputs"
    params = code[0]
    assert "parameters" in params.metadata.get("tags", []), f"{name}: first code cell is not tagged 'parameters'"
    assert "default_workdir()" in params.source and "WORKDIR" in params.source
    assert nb.metadata.kernelspec.name == "python3"


# ------------------------------------------------------------------ executing


@pytest.fixture(scope="session")
def kernel_name(tmp_path_factory):
    """``python3``, resolving to this interpreter (jupyter_client swaps a spec's "python" for
    sys.executable); registered into a temporary prefix when no spec is installed."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    mp = pytest.MonkeyPatch()
    try:
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:
        from ipykernel.kernelspec import install

        prefix = tmp_path_factory.mktemp("kernel")
        install(prefix=str(prefix))
        mp.setenv("JUPYTER_PATH", str(prefix / "share" / "jupyter"))
    yield "python3"
    mp.undo()


@pytest.fixture(scope="module")
def smoke_workdir(module_tmp):
    """Smoke sweeps in a fresh workdir and data dir (datasets and the XLA cache shared by the three)."""
    root = module_tmp
    env = {**os.environ, "HPE_WORKDIR": str(root / "work"), "HPE_DATA_DIR": str(root / "tfds"), "PYTHONUNBUFFERED": "1"}
    for module, extra in SWEEPS:
        t0 = time.time()
        cmd = [
            sys.executable,
            "-m",
            f"experiments.{module}",
            "--preset",
            "smoke",
            "--workdir",
            str(root / "work"),
            "--no-progress",
            *extra,
        ]
        r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"{' '.join(cmd)} failed:\n{r.stderr[-3000:]}"
        print(f"{module}: {time.time() - t0:.0f} s")
    return root


def execute(name, kernel_name, env: dict):
    from nbclient import NotebookClient

    nb = read(name)
    client = NotebookClient(nb, kernel_name=kernel_name, timeout=300, resources={"metadata": {"path": str(REPO)}})
    client.execute(env={**os.environ, **env})
    return nb


def outputs_of(nb) -> tuple[str, int]:
    """All text outputs joined, and the number of figures (PNG outputs)."""
    text, images = [], 0
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            if out.output_type == "stream":
                text.append(out.text)
            elif "data" in out:
                images += "image/png" in out.data
                text.append(out.data.get("text/markdown", "") + out.data.get("text/plain", ""))
    return "\n".join(text), images


@pytest.mark.slow
def test_every_notebook_runs_on_smoke_results(smoke_workdir, kernel_name):
    # One test, not one per notebook: under pytest-xdist each worker would build its own smoke sweeps.
    from nbclient.exceptions import CellExecutionError

    failures = []
    for name in NOTEBOOKS:
        env = {"HPE_WORKDIR": str(smoke_workdir / "work"), "HPE_DATA_DIR": str(smoke_workdir / "tfds")}
        if name in N_IMAGES:
            env["HPE_NB_N_IMAGES"] = N_IMAGES[name]
        t0 = time.time()
        try:
            nb = execute(name, kernel_name, env)
        except CellExecutionError as e:
            failures.append(f"{name}: a cell raised:\n{str(e)[-3000:]}")
            continue
        print(f"{name}: {time.time() - t0:.0f} s")
        text, images = outputs_of(nb)
        strings, min_images = EXPECTED[name]
        failures += [f"{name}: {s!r} not in its outputs" for s in strings if s not in text]
        if images < min_images:
            failures.append(f"{name}: {images} figures, expected at least {min_images}")
    assert not failures, "\n".join(failures)


def test_a_missing_workdir_names_the_command_that_creates_it(tmp_path, kernel_name):
    from nbclient.exceptions import CellExecutionError

    with pytest.raises(
        CellExecutionError, match=r"(?s)FileNotFoundError.*no beta_sweep results.*python -m experiments\.beta_sweep"
    ):
        execute(
            "02_latent_space", kernel_name, {"HPE_WORKDIR": str(tmp_path / "nothing"), "HPE_DATA_DIR": str(tmp_path)}
        )
