"""The rollout benchmark runs on a tiny workload and prints one valid JSON object."""

from __future__ import annotations

import json

import pytest

from gpreps.bench import rollout
from gpreps.errors import ConfigError

KEYS = {
    "fast_particle_steps_per_s",
    "gpytorch_particle_steps_per_s",
    "speedup",
    "matmul_gflops",
    "fast_gflops",
    "max_rel_err_mean",
    "max_rel_err_var",
    "particles",
    "inducing",
    "input_dim",
    "output_dim",
    "steps",
}

TINY = [
    "--particles", "64", "--inducing", "6", "--input-dim", "3", "--output-dim", "2",
    "--steps", "3", "--gpytorch-steps", "2", "--repeats", "1", "--fit-iterations", "3", "--json",
]  # fmt: skip


@pytest.mark.parametrize(
    "extra", [[], ["--shared-kernel", "--approximation", "vfe"], ["--dtype", "float64"]]
)
def test_bench_prints_json(capsys, extra):
    result = rollout.main(TINY + extra)
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    parsed = json.loads(out[0])
    assert KEYS <= parsed.keys()
    assert parsed == json.loads(json.dumps(result))
    assert parsed["particles"] == 64 and parsed["inducing"] == 6
    assert parsed["fast_particle_steps_per_s"] > 0 and parsed["speedup"] > 0
    tol = 1e-9 if "float64" in extra else 5e-3
    assert parsed["max_rel_err_mean"] < tol and parsed["max_rel_err_var"] < tol
    assert ("fast_shared_particle_steps_per_s" in parsed) == ("--shared-kernel" in extra)


def test_bench_rejects_bad_sizes():
    with pytest.raises(ConfigError, match="particles"):
        rollout.run_benchmark(particles=0)
