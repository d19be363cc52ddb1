"""``l4acados race`` as a study: serial, two worker processes and a local Ray give the same
table (timings aside) for the same seeds; the table carries confidence intervals and the
violation rates of the tightened constraint; ``--resume`` reuses every finished task."""

from __future__ import annotations

import json

import pytest

ARGS = ["--rows", "exact-rti,zo-d0-rti", "--steps", "20", "--seeds", "2", "--no-plots",
        "--no-progress"]


def _table(md: str) -> list[list[str]]:
    """Table I's cells without the timing columns (which differ from run to run)."""
    lines = [v for v in md.split("\n\n")[1].splitlines() if v.startswith("| ")]
    cells = [[c.strip() for c in v.strip("|").split("|")] for v in lines]
    keep = [i for i, h in enumerate(cells[0]) if not h.startswith("Time")]
    return [[row[i] for i in keep] for row in cells]


def _deterministic(data: dict) -> dict:
    return {k: {s: {m: v for m, v in r.items() if not m.startswith("time")}
                for s, r in row["per_seed"].items()} for k, row in data["study"].items()}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    pytest.importorskip("gpytorch")
    from l4acados.examples.race_car.simulate import main

    out = {}
    for name, extra in (("serial", []), ("workers", ["--workers", "2"]),
                        ("ray", ["--ray", "--workers", "2"])):
        if name == "ray":
            pytest.importorskip("ray")
        d = tmp_path_factory.mktemp(f"race_{name}")
        assert main([*ARGS, "--out", str(d), *extra]) == 0
        out[name] = (d, (d / "table.md").read_text(), json.loads((d / "table.json").read_text()))
    return out


def test_serial_workers_and_ray_give_the_same_table(runs):
    _, md, data = runs["serial"]
    for name in ("workers", "ray"):
        assert _table(runs[name][1]) == _table(md), name
        calibration = runs[name][1].split("## Calibration")[1]
        assert calibration == md.split("## Calibration")[1], name
        assert _deterministic(runs[name][2]) == _deterministic(data), name
    assert data["tasks"] == {"total": 8, "finished": 8, "failed": 0, "resumed": 0,
                             "errors": {}}
    assert runs["ray"][2]["runner"] == "Ray (local)"


def test_table_has_confidence_intervals_and_violation_rates(runs):
    _, md, data = runs["serial"]
    header, *rows = _table(md)
    assert "viol. e_c > r [%]" in header and "target 1-p [%]" in header
    assert len(rows) == 2 and "Tasks: 8, 8 finished, 0 failed" in md
    zo = dict(zip(header, rows[1], strict=True))
    assert zo["target 1-p [%]"] == "1.0" and zo["seeds"] == "2/2"
    assert "±" in zo["Cost"] and "[" in zo["Cost"]  # mean ± std [CI]
    row = data["study"]["zo-d0-rti"]
    # QPs not converged, summed over the seeds (SQP-RTI's status 0 does not tell)
    assert row["qp_unconverged"] == sum(row["per_seed"][s]["qp_unconverged"] for s in "01")
    assert zo["QPs not converged"] == str(row["qp_unconverged"]) == "0"
    assert row["seeds"] == [0, 1] and row["violation_target"] == pytest.approx(0.01)
    rate = row["summary"]["violation_rate_upper"]
    per_seed = [row["per_seed"][s]["violations"]["upper"]["rate"] for s in ("0", "1")]
    assert rate["mean"] == pytest.approx(sum(per_seed) / 2)
    assert rate["ci_low"] <= rate["mean"] <= rate["ci_high"]
    # the two seeds saw different noise
    assert row["per_seed"]["0"]["cost"] != row["per_seed"]["1"]["cost"]


def test_resume_reuses_every_finished_task(runs):
    from l4acados.examples.race_car.simulate import main

    d, md, data = runs["serial"]
    assert main([*ARGS, "--out", str(d), "--resume"]) == 0
    again = json.loads((d / "table.json").read_text())
    assert again["tasks"]["resumed"] == 8
    assert (d / "table.md").read_text().split("Tasks:")[0] == md.split("Tasks:")[0]
    assert again["study"] == data["study"]
