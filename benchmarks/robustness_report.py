"""The robustness job's report: condition names, the tables (balance fractions, chatter)
and the figure, from a ``robustness.json`` document (``benchmarks.robustness``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def condition_names(cases) -> dict:
    """``{name: {"kind", "level", ...}}`` for robustness.json, in the order of ``cases``:
    name = the case's label (made unique if two levels print alike), kind = its group
    (nominal, m, L, R, friction, noise, push), level = its size on that axis (relative
    change for the parameters, sigma_theta in rad for the noise, N s for the pushes),
    beside the label, group, size and the Condition's fields."""
    out = {}
    for c in cases:
        name, i = c.label, 2
        while name in out:
            name, i = f"{c.label} ({i})", i + 1
        out[name] = {"kind": c.group, "level": float(c.size), "label": name,
                     "group": c.group, "size": float(c.size),
                     **{f: float(v) for f, v in c.condition._asdict().items()}}
    return out


def fractions(doc: dict) -> dict:
    """``{condition name: {algorithm: fraction of its trials that balance}}`` (NaN, written
    as null, where an algorithm had no controller to evaluate)."""
    return {name: {a: r["rows"][k]["fraction"] for a, r in doc["algorithms"].items()}
            for k, name in enumerate(doc["conditions"])}


# ------------------------------------------------------------------ table and figure


def _ci(row: dict):
    """The interval the table and the figure show: the two-way bootstrap's (the Wilson
    interval in a robustness.json written before it had one)."""
    return row.get("ci95_two_way_bootstrap") or row["ci95_wilson"]


def _text_table(cols: list[str], rows: list[list[str]]) -> list[str]:
    """The header, its rule and the rows, each column padded to its widest cell."""
    widths = [max(len(col), *(len(r[i]) for r in rows)) for i, col in enumerate(cols)]

    def line(cells):
        return "  ".join(x.ljust(w) for x, w in zip(cells, widths, strict=True))

    return [line(cols), line(["-" * w for w in widths])] + [line(r) for r in rows]


def format_table(doc: dict) -> str:
    algos = list(doc["algorithms"])
    learners = {a: r for a, r in doc["algorithms"].items() if not r.get("reference")}
    ref = [f"{a}: the hand-designed reference, {r['n_trials']} trials per condition"
           + (f", force clipped to +-{r['clip_level']:g} of the limit"
              if r.get("clip_level") else "")
           for a, r in doc["algorithms"].items() if r.get("reference")]
    head = (f"Robustness on {doc['env']}: fraction of trials that balance {doc['spec']['steps']}"
            f" steps, 95 % CI (bootstrap over controllers and trials: every controller runs "
            f"the same trials); {doc['trials']} trials per controller and condition; "
            "controllers = successful training runs: "
            + ", ".join(f"{a} {r['n_evaluated']} of {r['n_runs']}" for a, r in learners.items())
            + "".join(f"; {x}" for x in ref))
    cols = ["condition"] + algos
    rows = []
    for k, c in enumerate(_condition_list(doc)):
        cells = [c["label"]]
        for a in algos:
            r = doc["algorithms"][a]["rows"][k]
            if not r["n_trials"]:
                cells.append("-")
                continue
            lo, hi = _ci(r)
            cell = f"{100 * r['fraction']:.1f} % [{100 * lo:.0f}, {100 * hi:.0f}]"
            if r["n_nonfinite"]:
                cell += f" NaN {r['n_nonfinite']}"
            cells.append(cell)
        rows.append(cells)
    tail = ["", chatter_table(doc)]
    if doc.get("targets"):
        tail += ["", targets_table(doc)]
    return "\n".join([head, *_text_table(cols, rows), *tail])


#: the deployment targets of a controller for the robot as built (env ``nxtway``): the
#: fraction of trials that balance, per condition group, up to a perturbation size, and
#: the nominal chatter against the reference LQR's on the same trials
TARGETS = {
    "nominal": (0.0, 0.99),
    "m": (0.3, 0.95), "L": (0.3, 0.95), "R": (0.3, 0.95), "friction": (0.3, 0.95),
    "motor": (0.2, 0.95), "battery": (math.inf, 0.95),
    "noise": (0.01, 0.95), "push": (0.02, 0.95),
}
#: the most a learner's nominal median chatter may be, as a multiple of the LQR's
CHATTER_RATIO = 2.0


def targets(doc: dict, reference: str = "lqr") -> list[dict]:
    """Every learner's deployment targets (:data:`TARGETS`, :data:`CHATTER_RATIO`) against
    this document: one row per learner, condition and chatter measure, with ``target``,
    ``measured`` and ``met``. A condition beyond a group's size, or of a group without a
    target, is not a target; the chatter rows need the reference's row."""
    conds = _condition_list(doc)
    ref = doc["algorithms"].get(reference)
    out = []
    for a, r in doc["algorithms"].items():
        if r.get("reference"):
            continue
        for k, c in enumerate(conds):
            size_max, need = TARGETS.get(c["group"], (-1.0, None))
            if need is None or abs(c["size"]) > size_max + 1e-9 or not r["rows"]:
                continue
            got = r["rows"][k]["fraction"]
            out.append({"algorithm": a, "what": c["label"], "target": f">= {100 * need:g} %",
                        "measured": f"{100 * got:.1f} %",
                        "met": bool(math.isfinite(got) and got >= need)})
        nominal = next((k for k, c in enumerate(conds) if c["group"] == "nominal"), None)
        if ref is None or nominal is None or not r["rows"]:
            continue
        for m in ("rms_theta_dot", "rms_force_change"):
            mine = r["rows"][nominal].get(f"{m}_median", math.nan)
            theirs = ref["rows"][nominal].get(f"{m}_median", math.nan)
            ratio = mine / theirs if theirs else math.nan
            out.append({"algorithm": a, "what": f"{m} nominal / {reference}'s",
                        "target": f"<= {CHATTER_RATIO:g}", "measured": f"{ratio:.2f}",
                        "met": bool(math.isfinite(ratio) and ratio <= CHATTER_RATIO)})
    return out


def targets_table(doc: dict) -> str:
    """:func:`targets` as text: the rows, then per learner how many are met."""
    rows = targets(doc)
    if not rows:
        return ""
    cols = ["algorithm", "target of", "target", "measured", "met"]
    cells = [[t["algorithm"], t["what"], t["target"], t["measured"],
              "yes" if t["met"] else "NO"] for t in rows]
    tally = []
    for a in dict.fromkeys(t["algorithm"] for t in rows):
        mine = [t for t in rows if t["algorithm"] == a]
        tally.append(f"{a}: {sum(t['met'] for t in mine)} of {len(mine)} targets met")
    return "\n".join(["Deployment targets (the robot as built)", *_text_table(cols, cells),
                      "; ".join(tally)])


def chatter_table(doc: dict) -> str:
    """Chatter next to success: per algorithm and condition kind nominal, the median over
    the balanced trials of the RMS of theta_dot and of the force change per step, with
    95 % bootstrap CIs (imqelm_jax.robustness.chatter)."""
    conds = _condition_list(doc)
    k = next((i for i, c in enumerate(conds) if c.get("group") == "nominal"), 0)
    cols = ["algorithm", "balanced", "rms theta_dot [rad/s] [95% CI]",
            "rms force change/step [N] [95% CI]"]
    rows = []
    for a, r in doc["algorithms"].items():
        row = r["rows"][k] if r["rows"] else {}
        if not row.get("n_trials"):
            rows.append([a, "-", "-", "-"])
            continue
        cells = [a, f"{row.get('n_balanced', '?')} of {row['n_trials']}"]
        for m in ("rms_theta_dot", "rms_force_change"):
            v, (lo, hi) = row.get(f"{m}_median"), row.get(f"{m}_median_ci95", (None, None))
            cells.append("-" if v is None or not math.isfinite(v) else
                         f"{v:.4g} [{lo:.4g}, {hi:.4g}]")
        rows.append(cells)
    label = conds[k].get("label", "nominal") if conds else "nominal"
    return "\n".join([f"Chatter on {label}, over the balanced trials (medians)",
                      *_text_table(cols, rows)])


def _condition_list(doc: dict) -> list[dict]:
    """robustness.json's conditions in table order (a {name: condition} mapping; a list in
    files written before the mapping)."""
    c = doc["conditions"]
    return list(c.values()) if isinstance(c, dict) else list(c)


def make_figure(doc: dict, out: Path) -> list[str]:
    """Fraction balancing against perturbation size: one panel per sweep, one line per
    algorithm with its 95 % band (:func:`_ci`), the nominal point at size 0 of every panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from imqelm_jax.figures import _color, _save

    conds = _condition_list(doc)
    groups = {c["group"] for c in conds}
    panels = [(g, label) for g, label in (
        ("m", "body mass m: change [%]"), ("L", "axle to CoM L: change [%]"),
        ("R", "wheel radius R: change [%]"), ("friction", "friction f_m, f_w: change [%]"),
        ("motor", "motor constants K_t, K_b: change [%]"), ("battery", "battery [V]"),
        ("noise", "sensor noise: std of theta [rad]"),
        ("push", "push: impulse at the CoM [N s]")) if g in groups or g in ("m", "L", "R",
                                                                           "friction")]
    nominal = [k for k, c in enumerate(conds) if c["group"] == "nominal"]
    written: list[str] = []
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    with plt.rc_context({"svg.fonttype": "none"}):
        ncol = -(-len(panels) // 2)
        fig, axes = plt.subplots(2, ncol, figsize=(3.7 * ncol, 6.5), sharey=True)
        for ax in axes.ravel()[len(panels):]:
            ax.set_visible(False)
        for ax, (group, xlabel) in zip(axes.ravel(), panels, strict=False):
            ks = [k for k, c in enumerate(conds) if c["group"] == group]
            if group != "battery":  # the nominal battery is not a level of that axis
                ks = nominal + ks
            scale = 100.0 if group in ("m", "L", "R", "friction", "motor") else 1.0
            xs = np.array([conds[k]["size"] * scale for k in ks])
            order = np.argsort(xs, kind="stable")
            for j, (a, r) in enumerate(doc["algorithms"].items()):
                if not r["n_evaluated"]:
                    continue
                y = np.array([r["rows"][k]["fraction"] for k in ks])[order]
                lo = np.array([_ci(r["rows"][k])[0] for k in ks])[order]
                hi = np.array([_ci(r["rows"][k])[1] for k in ks])[order]
                c = (("0.55" if r.get("clip_level") else "k") if r.get("reference")
                     else _color(a, j))
                what = (f"reference, {r['n_trials']} trials" if r.get("reference") else
                        f"{r['n_evaluated']} controllers")
                ax.fill_between(xs[order], lo, hi, color=c, alpha=0.15, lw=0)
                ax.plot(xs[order], y, marker="o", ms=3, color=c, lw=1.2,
                        ls="--" if r.get("reference") else "-", label=f"{a} ({what})")
            ax.set_xlabel(xlabel, fontsize=9)
            if group in ("noise", "push") and len(ks) > 2:
                # levels over decades; linear near 0 so that the nominal point shows
                ax.set_xscale("symlog", linthresh=float(np.sort(xs)[1]))
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            if group == "noise":
                ax.set_title(f"std of theta_dot = {doc['noise_rate_ratio']:g} x std of theta "
                             "[rad/s]", fontsize=8)
            if group == "push":
                ax.set_title(f"one push per {doc['spec']['push_interval']} steps, random time "
                             "and sign", fontsize=8)
        for ax in axes[:, 0]:
            ax.set_ylabel("fraction of trials balancing [-]")
        axes[0, 0].legend(fontsize=7, loc="lower left")
        seeds = ", ".join(f"{r['n_evaluated']} of {r['n_runs']} seeds of {a}"
                          for a, r in doc["algorithms"].items() if not r.get("reference"))
        fig.suptitle(f"Robustness of the trained controllers on {doc['env']}: fraction of "
                     f"trials lasting {doc['spec']['steps']} steps (bands: 95 % bootstrap over "
                     "controllers and trials)\n"
                     f"controllers = successful training runs: {seeds}; {doc['trials']} "
                     "trials per controller and condition", fontsize=9)
        fig.tight_layout()
        _save(fig, fig_dir, "robustness", written)
        plt.close(fig)
    return written


# ------------------------------------------------------------------ main
