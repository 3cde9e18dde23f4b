"""The XLA:CPU default hpe_jax sets at import: added once, never over the user's choice, and in effect."""

import json
import os
import subprocess
import sys

import pytest

from hpe_jax import xla_cpu


def test_adds_the_flag_once_after_the_users_flags(monkeypatch):
    monkeypatch.setattr(xla_cpu, "_backend_started", lambda: False)  # this test process may have one
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert xla_cpu.apply_defaults(env) is True
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {xla_cpu.EIGEN_CONV_FLAG}"
    assert xla_cpu.eigen_convolutions(env)
    assert xla_cpu.apply_defaults(env) is False and env["XLA_FLAGS"].count("ynn") == 1


@pytest.mark.parametrize("env", [
    {"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=+individual_convolution"},  # the user's choice
    {"HPE_XLA_DEFAULTS": "0"},
])
def test_leaves_the_users_choice_alone(env, monkeypatch):
    monkeypatch.setattr(xla_cpu, "_backend_started", lambda: False)
    before = dict(env)
    assert xla_cpu.apply_defaults(env) is False and env == before
    assert not xla_cpu.eigen_convolutions(env)


CONV_PROBE = """
import json, os
{before}
import hpe_jax, jax, jax.numpy as jnp
f = jax.jit(lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), [(1, 1)] * 2,
                                                      dimension_numbers=("NHWC", "HWIO", "NHWC")))
hlo = f.lower(jax.ShapeDtypeStruct((2, 16, 16, 64), jnp.float32),
              jax.ShapeDtypeStruct((3, 3, 64, 64), jnp.float32)).compile().as_text()
print(json.dumps({{"ynn": hlo.count("__ynn_fusion"), "eigen": hpe_jax.xla_cpu.eigen_convolutions()}}))
"""


def probe(before: str = "", **env) -> dict:
    full = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "HPE_XLA_DEFAULTS")}
    out = subprocess.run([sys.executable, "-c", CONV_PROBE.format(before=before)], env={**full, **env},
                         capture_output=True, text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not xla_cpu._jaxlib_has_flag(), reason="this jaxlib has no YNN fusion flag")
def test_the_flag_takes_convolutions_off_ynnpack():
    assert probe() == {"ynn": 0, "eigen": True}
    assert probe(HPE_XLA_DEFAULTS="0") == {"ynn": 1, "eigen": False}  # jaxlib's own default


@pytest.mark.skipif(not xla_cpu._jaxlib_has_flag(), reason="this jaxlib has no YNN fusion flag")
def test_too_late_after_a_backend_started_so_not_claimed():
    assert probe(before="import jax; jax.numpy.ones(1).block_until_ready()") == {"ynn": 1, "eigen": False}
