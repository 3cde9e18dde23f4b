"""The notebooks: stored without outputs, parameters first, and every one runs top to bottom on smoke
sweeps produced here (alpha_sweep and beta_sweep on a subset of cells, severity_sweep whole), every section
showing content: a figure with more than one x value (or an image grid), or a table of values."""

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import nbformat
import pytest

pytestmark = pytest.mark.slow  # the fast tier (pytest -m "not slow") leaves these out

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = ("01_results", "02_latent_space", "03_occlusion_severity", "04_predictions")
# The cells the notebooks read (beta_sweep and severity_sweep also train their teacher). The beta sweep has the
# default preset's shape: students of 2 epochs (a curve per run), and 2 seeds (error bars, a seed comparison).
SWEEPS = (
    ("alpha_sweep", ["--only", "alpha_1", "alpha_2"]),
    ("beta_sweep", ["--only", "beta_0", "beta_0.999", "--seeds", "2", "--set", "student_epochs=2"]),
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
            "### beta_sweep: seed 0 vs seed 1",
            "| run | epoch 1 | epoch 2 | last epoch change % |",
            "alpha_sweep: no run evaluated after more than one epoch",  # its cells train one epoch each
        ],
        7,  # bars: 2 sweeps x 2 sets; alpha and beta curves; the beta sweep's epoch curves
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
# Figures are recorded as the cells make them (Figure.__init__ patched in a cell run first) and summed up by a
# cell run last: per figure the execution count of its cell, its image panels and its distinct data x values.
TRACK_FIGURES = """
import IPython, matplotlib.figure as _mf
_FIGURES, _init = [], _mf.Figure.__init__
def _tracked(self, *args, **kwargs):
    _init(self, *args, **kwargs)
    _FIGURES.append((IPython.get_ipython().execution_count - 1, self))  # the counter is the next cell's
_mf.Figure.__init__ = _tracked
"""
SUM_FIGURES = """
import json
def _xs(fig):
    xs = set()
    for ax in fig.axes:
        data = [line for line in ax.get_lines() if line.get_transform() == ax.transData]  # not axhline's
        xs.update(float(x) for line in data for x in line.get_xdata())
        xs.update(round(p.get_x(), 6) for p in ax.patches)
    return len(xs)
print("FIGURES=" + json.dumps([[n, sum(len(ax.images) for ax in f.axes), _xs(f)] for n, f in _FIGURES]))
"""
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


def execute(name, kernel_name, env: dict, track: bool = False):
    from nbclient import NotebookClient

    nb = read(name)
    if track:
        nb.cells.insert(0, nbformat.v4.new_code_cell(TRACK_FIGURES))
        nb.cells.append(nbformat.v4.new_code_cell(SUM_FIGURES))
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


def sections(nb) -> dict[str, dict]:
    """Per ``## `` heading: its outputs' text, its markdown tables (rows of cells) and its figures
    (``[image panels, distinct x values]``, from the tracking cells)."""
    (figures,) = [
        json.loads(out.text.split("FIGURES=", 1)[1])
        for out in nb.cells[-1].get("outputs", [])
        if out.output_type == "stream" and "FIGURES=" in out.text
    ]
    out, heading, of_cell = {}, None, {}
    for cell in nb.cells[1:-1]:
        if cell.cell_type == "markdown" and cell.source.startswith("## "):
            heading = cell.source.splitlines()[0][3:]
            out[heading] = {"text": "", "tables": [], "figures": []}
        elif cell.cell_type == "code" and heading is not None:
            of_cell[cell.execution_count] = heading
            text = "".join(o.get("text", "") + o.get("data", {}).get("text/markdown", "") for o in cell.outputs)
            out[heading]["text"] += text
            out[heading]["tables"] += markdown_tables(text)
    for count, images, xs in figures:
        if count in of_cell:
            out[of_cell[count]]["figures"].append((images, xs))
    return out


def markdown_tables(text: str) -> list[list[list[str]]]:
    """The markdown tables in ``text``, each a list of its data rows' cells."""
    tables, rows = [], None
    for line in [*text.splitlines(), ""]:
        if re.fullmatch(r"\|(-+\|)+", line):  # the header's underline
            continue
        if line.startswith("|"):
            rows = [] if rows is None else rows + [[c.strip() for c in line.strip("|").split("|")]]
        elif rows is not None:
            tables.append(rows)
            rows = None
    return tables


def empty_sections(name, nb) -> list[str]:
    """What a newcomer would meet as an empty section: no figure of more than one x value (or images) and
    no table of values; a table with a column of dashes only; a plot of one column of dots."""
    problems = []
    for heading, sec in sections(nb).items():
        shown = [f for f in sec["figures"] if f[0] or f[1] > 1]
        valued = [t for t in sec["tables"] if t and any(re.search(r"\d", c) for row in t for c in row)]
        if not shown and not valued:
            problems.append(f"{name}: section {heading!r} shows nothing: {sec['text'][:300]!r}")
        for images, xs in sec["figures"]:
            if not images and xs < 2:
                problems.append(f"{name}: section {heading!r} plots {xs} x value(s)")
        for t in sec["tables"]:
            for j in range(len(t[0]) if t else 0):
                if all(row[j] in ("–", "") for row in t if j < len(row)):
                    problems.append(f"{name}: section {heading!r} has a table column of dashes only: {t[:2]}")
    return problems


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
            nb = execute(name, kernel_name, env, track=True)
        except CellExecutionError as e:
            failures.append(f"{name}: a cell raised:\n{str(e)[-3000:]}")
            continue
        print(f"{name}: {time.time() - t0:.0f} s")
        text, images = outputs_of(nb)
        strings, min_images = EXPECTED[name]
        failures += [f"{name}: {s!r} not in its outputs" for s in strings if s not in text]
        if images < min_images:
            failures.append(f"{name}: {images} figures, expected at least {min_images}")
        failures += empty_sections(name, nb)
    assert not failures, "\n".join(failures)


def test_a_missing_workdir_names_the_command_that_creates_it(tmp_path, kernel_name):
    from nbclient.exceptions import CellExecutionError

    with pytest.raises(
        CellExecutionError, match=r"(?s)FileNotFoundError.*no beta_sweep results.*python -m experiments\.beta_sweep"
    ):
        execute(
            "02_latent_space", kernel_name, {"HPE_WORKDIR": str(tmp_path / "nothing"), "HPE_DATA_DIR": str(tmp_path)}
        )


def test_the_section_check_flags_what_a_newcomer_met():
    """The check itself: the alpha sweep's one column of dots, a column of '–' only, a section with a note only."""
    new = nbformat.v4
    stream = lambda text: new.new_output("stream", name="stdout", text=text)  # noqa: E731
    cells = [new.new_code_cell("track")]
    for k, (heading, text) in enumerate(
        [
            ("Epochs", ""),
            ("Compared", "| set | delta_mean |\n|---|---|\n| a | – |\n"),
            ("Quiet", "nothing to show\n"),
            ("Fine", "| set | mean |\n|---|---|\n| a | 1.5 |\n"),
        ]
    ):
        cells += [new.new_markdown_cell(f"## {heading}"), new.new_code_cell("", execution_count=k + 2)]
        cells[-1].outputs = [stream(text)] if text else []
    cells.append(new.new_code_cell("sum"))
    cells[-1].outputs = [stream("FIGURES=[[2, 0, 1], [5, 0, 4]]\n")]  # Epochs: one x value; Fine: four
    problems = empty_sections("nb", new.new_notebook(cells=cells))
    assert any("'Epochs' plots 1 x value" in p for p in problems)
    assert any("'Compared' has a table column of dashes only" in p for p in problems)
    assert any("'Quiet' shows nothing" in p for p in problems)
    assert not [p for p in problems if "'Fine'" in p] and len(problems) == 5, problems  # +2: nothing shown
