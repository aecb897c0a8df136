import json
import subprocess
import sys

import pytest

from benchmarks import sweep

SMALL = ["--seeds", "3", "--algos", "im-q-elm,q-elm", "--set", "protocol.max_failures=3",
         "--set", "protocol.success_steps=200",
         "--set", "protocol.chunk_steps=256", "--set", "agent.replay_size=256", "--quiet"]


def test_sweep_writes_results_json(tmp_path, capsys):
    assert sweep.main(SMALL + ["--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    algos = doc["algorithms"]
    assert set(algos) == {"im-q-elm", "q-elm"}
    for r in algos.values():
        for key in ("success_rate", "failures_median", "failures_mean", "balance_time_s_median",
                    "n_runs", "wall_s", "agent_steps_per_s", "per_run"):
            assert key in r
        assert r["n_runs"] == 3 and 0 <= r["success_rate"] <= 1
        assert len(r["per_run"]["trial_lengths"]) == 3
    assert doc["configs"]["q-elm"]["agent"]["intrinsic"] is False
    assert "im-q-elm minus q-elm" in doc["comparisons"]
    out = capsys.readouterr().out
    assert "paper: IM-Q-ELM" in out and "im-q-elm" in out


@pytest.mark.parametrize("args,message", [
    (["--seeds", "0"], "--seeds must be an integer"),
    (["--seeds", "many"], "--seeds must be an integer"),
    (["--set", "agent.gamma=2"], "agent.gamma must be in"),
    (["--set", "agent.kappa=-1"], "agent.kappa must be in (0.0, 1.0]"),
    (["--set", "agent.xi=abc"], "agent.xi must be a float"),
    (["--env", "moon"], "env must be one of"),
    (["--algos", "dqn"], "algo must be one of"),
    (["--env-set", "dt=-1"], "dt"),
    (["--env-set", "mass=1"], "unknown twip parameter"),
])
def test_bad_input_exits_2_without_traceback(args, message, tmp_path):
    p = subprocess.run([sys.executable, "-m", "benchmarks.sweep", *args, "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert message in p.stderr and "Traceback" not in p.stderr
