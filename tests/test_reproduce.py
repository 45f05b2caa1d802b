"""The Figure 2 reproduction: the quick preset end to end, and the claim checks."""

import json
import math

import numpy as np
import pytest

from jointlimit.experiments.reproduce import FULL, QUICK, evaluate_claims, reproduce, write_outputs


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    res = reproduce(QUICK)
    return res, out, write_outputs(res, out)


def test_quick_preset_writes_every_output(quick):
    res, out, files = quick
    for name in (
        "points.csv",
        "curves.csv",
        "claims.json",
        "figure2.png",
        "interpretations_nodes.png",
        "grid_and_range.png",
        "reproduction.md",
    ):
        assert name in files and (out / name).stat().st_size > 100
    assert (out / "figure2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files


def test_every_point_is_finite_and_covers_the_preset(quick):
    res, _, _ = quick
    assert all(math.isfinite(r["mse"]) and math.isfinite(r["mse_raw"]) for r in res["points"])
    sweeps = {(r["sweep"], r["x"]) for r in res["points"]}
    assert {("nodes", n) for n in QUICK.nodes} <= sweeps
    assert {("range", h) for h in QUICK.half_angles} <= sweeps
    assert {("patterns", n) for n in QUICK.patterns} <= sweeps
    assert {("batch", b) for b in QUICK.batch_sizes} <= sweeps
    assert {("grid", g) for g in QUICK.grids} <= sweeps
    # one point per seed behind every curve value
    assert all(c["n"] == QUICK.seeds for c in res["curves"])


def test_claims_json_is_well_formed(quick):
    _, out, _ = quick
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims) == 6
    for c in claims:
        assert isinstance(c["claim"], str) and isinstance(c["holds"], bool)
        assert isinstance(c["rule"], str) and isinstance(c["numbers"], dict) and c["numbers"]


def test_epoch_semantics_make_batch_size_irrelevant(quick):
    res, _, _ = quick
    ys = [c["mse"] for c in res["curves"] if c["series"] == "discrete (epoch)"]
    assert len(ys) == len(QUICK.batch_sizes) and np.ptp(ys) == 0.0


def _curves(nodes, extra=()):
    """Synthetic curves for the claim rules: discrete 1.0 and chosen method curves."""
    rows = [{"sweep": "nodes", "x": n, "series": "discrete", "mse": 1.0} for n in nodes]
    rows += list(extra)
    return rows


def test_claim_rules_decide_on_the_numbers():
    nodes = FULL.nodes
    good = _curves(
        nodes,
        [
            {"sweep": "nodes", "x": n, "series": m, "mse": v}
            for n in nodes
            for m, v in (
                ("average", 0.7 + 0.05 * n),
                ("weighted", 0.6 + 0.05 * n),
                ("geometric", 0.5 if n >= 2 else (1.0 if n == 0 else 0.55)),
            )
        ],
    )
    claims = evaluate_claims(good, FULL)
    assert claims[0]["holds"] and claims[1]["holds"] and claims[2]["holds"]
    bad = [dict(r, mse=2.0) if r["series"] == "geometric" and r["x"] == 1 else r for r in good]
    assert not evaluate_claims(bad, FULL)[0]["holds"]  # geometric at 1 node worse
    rising = [dict(r, mse=0.9) if r["series"] == "geometric" and r["x"] == 5 else r for r in good]
    assert not evaluate_claims(rising, FULL)[2]["holds"]  # geometric not flat after 2
    swapped = [dict(r, mse=0.75) if r["series"] == "geometric" and r["x"] == 2 else r for r in good]
    assert not evaluate_claims(swapped, FULL)[1]["holds"]  # weighted below geometric


def test_cli_quick(tmp_path, capsys):
    from jointlimit.cli import main

    assert main(["reproduce", "--quick", "--seeds", "1", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert text.count("(1)") == 1 and "points in" in text
    assert len(json.loads((tmp_path / "claims.json").read_text())) == 6


def test_from_points_rederives_the_same_claims(quick, tmp_path):
    from jointlimit.experiments.reproduce import from_points

    res, out, _ = quick
    again = from_points(out / "points.csv")
    by_key = {(c["sweep"], c["x"], c["series"]): c["mse"] for c in res["curves"]}
    for c in again["curves"]:
        assert c["mse"] == pytest.approx(by_key[(c["sweep"], c["x"], c["series"])], rel=1e-12)
    assert not math.isfinite(again["seconds"])
    files = write_outputs(again, tmp_path)
    assert "Re-derived" in (tmp_path / "reproduction.md").read_text() and files
