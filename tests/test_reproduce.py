"""The Figure 2 reproduction: the quick preset end to end, and the claim checks."""

import contextlib
import io
import json
import math

import numpy as np
import pytest

from jointlimit.experiments import reproduce as reproduce_module
from jointlimit.experiments.reproduce import FULL, QUICK, evaluate_claims, write_outputs


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """The quick preset, run once through the command line (``reproduce --quick``):
    what reproduce() returned, the folder, the files write_outputs() wrote there, and
    what the command printed."""
    from jointlimit.cli import main

    out = tmp_path_factory.mktemp("reproduce")
    seen = {}

    def kept(fn):
        def call(*args, **kwargs):
            seen[fn.__name__] = fn(*args, **kwargs)
            return seen[fn.__name__]

        return call

    text = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(text):
        mp.setattr(reproduce_module, "reproduce", kept(reproduce_module.reproduce))
        mp.setattr(reproduce_module, "write_outputs", kept(reproduce_module.write_outputs))
        assert main(["reproduce", "--quick", "--out", str(out)]) == 0
    return seen["reproduce"], out, seen["write_outputs"], text.getvalue()


def test_quick_preset_writes_every_output(quick):
    res, out, files, _ = quick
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
    res, _, _, _ = quick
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
    _, out, _, _ = quick
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims) == 6
    for c in claims:
        assert isinstance(c["claim"], str) and isinstance(c["holds"], bool)
        assert isinstance(c["rule"], str) and isinstance(c["numbers"], dict) and c["numbers"]


def test_epoch_semantics_make_batch_size_irrelevant(quick):
    res, _, _, _ = quick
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


def test_cli_quick(quick):
    # (the fixture's run is the command's: its printed summary)
    res, out, _, text = quick
    assert text.count("(1)") == 1 and f"{len(res['points'])} points in" in text
    assert len(json.loads((out / "claims.json").read_text())) == 6


def test_from_points_rederives_the_same_claims(quick, tmp_path):
    from jointlimit.experiments.reproduce import from_points

    res, out, _, _ = quick
    again = from_points(out / "points.csv")
    by_key = {(c["sweep"], c["x"], c["series"]): c["mse"] for c in res["curves"]}
    for c in again["curves"]:
        assert c["mse"] == pytest.approx(by_key[(c["sweep"], c["x"], c["series"])], rel=1e-12)
    assert not math.isfinite(again["seconds"])
    files = write_outputs(again, tmp_path)
    text = (tmp_path / "reproduction.md").read_text()
    assert "Re-derived" in text and files
    # (the points do not record the run's settings: the report claims none of them)
    settings = text.split("\n\n")[1]
    assert "the rest as the run that made the points" in settings
    assert "1000 epochs" not in settings and "test set," not in settings


def test_from_points_refuses_the_training_options(quick, tmp_path, capsys):
    from jointlimit.cli import main

    _, out, _, _ = quick
    for extra in (["--quick"], ["--seeds", "3"]):
        argv = ["reproduce", "--from-points", str(out / "points.csv"), "--out", str(tmp_path)]
        assert main([*argv, *extra]) == 2
        err = capsys.readouterr().err
        assert f"{extra[0]} with --from-points" in err and "Traceback" not in err


def _points_with(quick, tmp_path, edit):
    """The quick run's points.csv with ``edit(rows)`` applied, written to a new file."""
    import csv

    _, out, _, _ = quick
    with open(out / "points.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    rows = edit(rows)
    path = tmp_path / "edited.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(
            f, fieldnames=["sweep", "x", "series", "seed", "mse", "mse_raw", "apex_deg"]
        )
        w.writeheader()
        w.writerows(rows)
    return path, rows


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        ("mse", "1e308", "mse must be a number from 0 to 1e+06"),
        ("mse_raw", "-1", "mse_raw must be a number from 0"),
        ("apex_deg", "nan", "apex_deg must be twice x in the range sweep"),
        ("apex_deg", "abc", "apex_deg must be twice x"),
        ("apex_deg", "-5", "apex_deg must be twice x"),
    ],
)
def test_from_points_refuses_values_no_run_writes(column, value, message, quick, tmp_path, capsys):
    """An MSE of 1e308 passed as finite and ended in the figure's arange (a traceback);
    apex_deg was not read at all, and a NaN or a word in it was copied into the
    written points.csv."""
    from jointlimit.cli import main

    def edit(rows):
        edit.i = next(k for k, r in enumerate(rows) if r["sweep"] == "range")
        rows[edit.i][column] = value
        return rows

    bad, _ = _points_with(quick, tmp_path, edit)
    i = edit.i
    assert main(["reproduce", "--from-points", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: line {i + 2}: {message}" in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("sweep", "x", "words"),
    [
        ("nodes", "1e308", "a whole number of runner-up nodes"),
        ("nodes", "-1", "a whole number of runner-up nodes"),
        ("nodes", "1.5", "a whole number of runner-up nodes"),
        ("range", "0", "a half-angle in degrees above 0"),
        ("range", "200", "a half-angle in degrees above 0 and at most 180"),
        ("batch", "0", "a whole batch size"),
        ("grid", "2.5", "a whole grid side"),
    ],
)
def test_from_points_refuses_an_x_no_sweep_writes(sweep, x, words, quick, tmp_path, capsys):
    """x = 1e308 (or -1) in the nodes sweep was read, and claim (3)'s least-squares slope
    came out of the overflowed fit (0.0) into claims.json as a verdict."""
    from jointlimit.cli import main

    def edit(rows):
        i = next(k for k, r in enumerate(rows) if r["sweep"] == sweep)
        rows[i]["x"] = x
        if rows[i]["apex_deg"]:
            rows[i]["apex_deg"] = str(2 * float(x))
        edit.line = i + 2
        return rows

    bad, _ = _points_with(quick, tmp_path, edit)
    assert main(["reproduce", "--from-points", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"line {edit.line}: x of the {sweep} sweep must be {words}" in err, err
    assert err.count("\n") == 1 and not (tmp_path / "o").exists()


def test_from_points_leaves_a_claim_without_its_points_undecided(quick, tmp_path):
    """Points of the nodes sweep alone: claim (6) read 'fails' with no batch point at all
    (claims (4) and (5) said 'no data'); claim (3) failed with no geometric point, and
    claim (4) then ended in a traceback."""
    from jointlimit.experiments.reproduce import from_points

    nodes, _ = _points_with(
        quick, tmp_path, lambda rows: [r for r in rows if r["sweep"] == "nodes"]
    )
    claims = from_points(nodes)["claims"]
    assert [c["holds"] is None for c in claims] == [False, False, False, True, True, True]
    no_geometric, _ = _points_with(
        quick, tmp_path, lambda rows: [r for r in rows if r["series"] != "geometric"]
    )
    # (claim (4) without geometric points raised a broadcast ValueError: a traceback)
    claims = from_points(no_geometric)["claims"]
    assert claims[2]["holds"] is None and claims[3]["holds"] is None
