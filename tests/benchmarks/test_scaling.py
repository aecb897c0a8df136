"""benchmarks/scaling.py: the fit, the memory check, bad input, and one tiny end-to-end run."""

import json
import math

import numpy as np
import pytest

from benchmarks import scaling


@pytest.mark.parametrize("exponent,prefactor", [(1.0, 0.02), (0.5, 3.0), (0.0, 7.0),
                                                (1.7, 1e-4)])
def test_power_law_fit_recovers_an_exact_power_law(exponent, prefactor):
    n = np.array([64, 256, 1024, 4096])
    fit = scaling.power_law_fit(n, prefactor * n ** exponent)
    assert fit["exponent"] == pytest.approx(exponent, abs=1e-9)
    assert fit["prefactor"] == pytest.approx(prefactor, rel=1e-9)


def test_power_law_fit_needs_two_distinct_positive_sizes():
    assert scaling.power_law_fit([64], [1.0]) is None
    assert scaling.power_law_fit([64, 64], [1.0, 2.0]) is None
    assert scaling.power_law_fit([64, 256], [1.0, 0.0]) is None


def _row(n, run_s, rss_gib):
    return {"seeds": n, "compile_s": 5.0, "run_s": run_s, "agent_steps_per_s": n * 1024 / run_s,
            "peak_rss_kib": rss_gib * scaling.KIB_PER_GIB}


def test_analyse_rates_against_64_seeds_and_memory_check():
    rows = [_row(16, 1.0, 0.5), _row(64, 2.0, 1.0), _row(256, 4.0, 2.0)]
    a = scaling.analyse(rows, limit_gib=24)
    assert a["reference_seeds"] == 64
    assert [r["rate_vs_ref"] for r in rows] == pytest.approx([0.5, 1.0, 2.0])
    assert a["fits"]["run_s"]["exponent"] == pytest.approx(0.5)
    assert a["fits"]["peak_rss"]["exponent"] == pytest.approx(0.5)
    assert a["memory_check"]["pass"] and a["memory_check"]["largest_seeds"] == 256
    assert not scaling.analyse([_row(64, 1.0, 1.0), _row(256, 1.0, 30.0)], 24)["memory_check"][
        "pass"]
    # a size whose process died (say, killed for memory) fails the check
    failed = scaling.analyse([_row(64, 1.0, 1.0), {"seeds": 4096, "error": "child failed"}], 24)
    assert not failed["memory_check"]["pass"] and failed["memory_check"]["failed_sizes"] == [4096]


def test_config_makes_every_run_take_exactly_the_steps():
    cfg = scaling.scaling_config("im-elm-ac-grad", 1024)
    p = cfg.protocol
    assert (p.max_steps, p.max_failures) == (1024, 1024) and p.success_steps > 1024
    assert p.chunk_steps == 1024
    # longer than the preset's chunk: the largest multiple of solve_every dividing the steps
    assert scaling.scaling_config("im-elm-ac-grad", 64 * 99).protocol.chunk_steps == 64 * 33


@pytest.mark.parametrize("args,option", [
    (["--sizes", "8"], "--sizes"), (["--sizes", "2,x"], "--sizes"),
    (["--sizes", "0,8"], "--sizes"), (["--steps", "100"], "--steps"),
    (["--steps", "0"], "--steps"), (["--algo", "dqn"], "--algo"),
    (["--memory-limit-gib", "-1"], "--memory-limit-gib"), (["--seed", "x"], "--seed"),
    (["--one", "0"], "--one"), (["--bogus"], "unrecognized"),
])
def test_bad_input_exits_2_with_one_line(args, option, capsys):
    assert scaling.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and option in err


def test_out_that_is_a_file_exits_2(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("")
    assert scaling.main(["--out", str(f)]) == 2
    assert "--out" in capsys.readouterr().err


def test_tiny_sizes_write_table_json_and_figure(tmp_path, capsys):
    # ase-ace compiles in seconds; the default im-elm-ac-grad takes ~15 s per size on 2 cores
    out = tmp_path / "scaling"
    assert scaling.main(["--sizes", "2,8", "--steps", "128", "--algo", "ase-ace",
                         "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "growth exponent of run time" in printed and "PASS" in printed
    doc = json.loads((out / "scaling.json").read_text())
    assert (out / "scaling.txt").read_text().strip() == printed.strip()
    for ext in ("png", "svg"):
        assert (out / f"scaling.{ext}").stat().st_size > 1000
    rows = doc["sizes"]
    assert [r["seeds"] for r in rows] == [2, 8]
    for r in rows:
        assert r["agent_steps"] == r["seeds"] * 128  # every run took exactly --steps steps
        assert r["compile_s"] > 0 and r["run_s"] > 0 and r["peak_rss_kib"] > 0
        assert r["peak_rss_gib"] == pytest.approx(r["peak_rss_kib"] / 1024 ** 2)
    # the exponents are the slopes of the measured numbers
    n = np.log([2, 8])
    for key, col in (("run_s", "run_s"), ("peak_rss", "peak_rss_kib")):
        slope = (math.log(rows[1][col]) - math.log(rows[0][col])) / (n[1] - n[0])
        assert doc["analysis"]["fits"][key]["exponent"] == pytest.approx(slope)
    assert doc["analysis"]["reference_seeds"] == 2 and rows[0]["rate_vs_ref"] == 1.0
    assert doc["machine"]["jax_version"] and doc["machine"]["device_count"] >= 1
    assert doc["settings"]["config"]["protocol"]["max_steps"] == 128
    assert doc["analysis"]["memory_check"]["pass"]


def test_fig_and_json_options_place_the_files(tmp_path, monkeypatch):
    # the children are replaced by fixed rows: this checks the parent's file handling only
    fake = {2: _row(2, 0.1, 0.4), 8: _row(8, 0.3, 0.5)}
    for r in fake.values():
        r.update(jax_version="x", device_count=1, platform="cpu", device_kind="cpu")
    monkeypatch.setattr(scaling, "run_child", lambda n, *a, **k: dict(fake[n]))
    rc = scaling.main(["--sizes", "2,8", "--steps", "128", "--out", str(tmp_path / "o"),
                       "--json", str(tmp_path / "j" / "s.json"),
                       "--fig", str(tmp_path / "f" / "fig.png"),
                       "--memory-limit-gib", "0.45"])
    assert rc == 1  # 0.5 GiB at 8 seeds does not fit 0.45 GiB
    doc = json.loads((tmp_path / "j" / "s.json").read_text())
    assert doc["analysis"]["memory_check"]["pass"] is False
    assert (tmp_path / "f" / "fig.png").exists() and (tmp_path / "f" / "fig.svg").exists()
    assert "FAIL" in (tmp_path / "o" / "scaling.txt").read_text()


def test_a_child_that_fails_gives_an_error_row():
    # --one 0 makes the child exit 2 at once: the parent records the size as failed
    row = scaling.run_child(0, "im-elm-ac-grad", 1024, 0)
    assert row["seeds"] == 0 and "exit status 2" in row["error"]
