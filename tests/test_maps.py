"""Saved maps: round trip, every corrupt-file case, atomic writes, the shipped map."""

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.cone import SwingCone
from jointlimit.som import maps
from jointlimit.som.datasets import uniform_cap_swings
from jointlimit.som.fit import fit_cone_map
from jointlimit.som.maps import MapFileError, load_map, save_map
from jointlimit.som.network import SOMConfig, SOMError


@pytest.fixture(scope="module")
def small_map():
    return fit_cone_map(SwingCone(30.0), patterns=200, config=SOMConfig(rows=4, cols=3, epochs=20))


def _arrays(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _rewrite(path, **changes):
    arrays = _arrays(path)
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def test_round_trip(small_map, tmp_path):
    p = save_map(small_map, tmp_path / "m.npz")
    got = load_map(p)
    np.testing.assert_array_equal(got.weights, small_map.weights)
    assert got.config == small_map.config
    assert got.threshold == small_map.threshold
    assert got.source == small_map.source
    assert got.cone == SwingCone(30.0)
    np.testing.assert_array_equal(got.qe_history, small_map.qe_history)


def test_no_suffix_added_and_no_temp_left(small_map, tmp_path):
    p = save_map(small_map, tmp_path / "plainname")
    assert p.exists() and p.name == "plainname"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["plainname"]


def test_file_is_pickle_free(small_map, tmp_path):
    p = save_map(small_map, tmp_path / "m.npz")
    for k, a in _arrays(p).items():
        assert a.dtype != object, k


def test_failed_write_leaves_old_file_and_no_temp(small_map, tmp_path, monkeypatch):
    p = save_map(small_map, tmp_path / "m.npz")
    before = p.read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(maps.np, "savez", boom)
    with pytest.raises(RuntimeError):
        save_map(small_map, p)
    assert p.read_bytes() == before
    assert [x.name for x in tmp_path.iterdir()] == ["m.npz"]


def test_missing_file(tmp_path):
    with pytest.raises(MapFileError, match="no such map file"):
        load_map(tmp_path / "absent.npz")


def test_not_a_zip(tmp_path):
    p = tmp_path / "junk.npz"
    p.write_bytes(b"this is not a map")
    with pytest.raises(MapFileError, match="not a readable"):
        load_map(p)


def test_truncated(small_map, tmp_path):
    p = save_map(small_map, tmp_path / "m.npz")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(MapFileError):
        load_map(p)


def test_single_npy(tmp_path):
    p = tmp_path / "w.npy"
    np.save(p, np.zeros((4, 4)))
    with pytest.raises(MapFileError, match="not an .npz"):
        load_map(p)


def test_pickled_object_refused(small_map, tmp_path):
    p = save_map(small_map, tmp_path / "m.npz")
    arrays = _arrays(p)
    arrays["config"] = np.array([{"rows": 4}], dtype=object)
    with open(p, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(MapFileError):
        load_map(p)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"weights": None}, "missing entries"),
        ({"format": np.array("something-else")}, "format is"),
        ({"format_version": np.array(99)}, "format version 99"),
        ({"grid": np.array([4, 4])}, "disagrees"),
        ({"grid": np.array([4.0, 3.0])}, "grid must be"),
        ({"weights": np.ones((11, 4)) * 0.5}, "shape"),
        ({"weights": np.full((12, 4), np.nan)}, "NaN"),
        ({"weights": np.zeros((12, 4))}, "norms"),
        ({"weights": np.ones((12, 4), dtype=np.int64)}, "float"),
        ({"config": np.array("{not json")}, "not valid JSON"),
        ({"config": np.array(json.dumps({"rows": 4, "cols": 3, "colour": 1}))}, "unknown"),
        ({"config": np.array(json.dumps({"rows": 4, "cols": 3, "phi": -1.0}))}, "phi"),
        ({"threshold": np.array([-1.0])}, "threshold"),
        ({"threshold": np.array([1.0, 2.0])}, "threshold"),
        ({"qe_history": np.array([np.inf])}, "NaN or infinite"),
        (
            {
                "source": np.array(
                    json.dumps(
                        {
                            "kind": "cone",
                            "half_angle_deg": 500.0,
                            "axis": [0, 0, 1],
                            "twist": "zero",
                        }
                    )
                )
            },
            "source",
        ),
        ({"source": np.array("[1, 2]")}, "JSON object"),
    ],
)
def test_corrupt_entries(small_map, tmp_path, changes, match):
    p = save_map(small_map, tmp_path / "m.npz")
    _rewrite(p, **changes)
    with pytest.raises(MapFileError, match=match) as info:
        load_map(p)
    assert str(p) in str(info.value)


def test_bad_zip_member(small_map, tmp_path):
    p = save_map(small_map, tmp_path / "m.npz")
    with zipfile.ZipFile(p, "a") as z:
        z.writestr("weights2.npy", b"\x93NUMPY garbage")
    # an unreadable member makes the file corrupt: refused, never silently dropped
    with pytest.raises(MapFileError, match="entry 'weights2'"):
        load_map(p)
    # an extra readable entry (from a later version, say) is ignored
    q = save_map(small_map, tmp_path / "n.npz")
    with zipfile.ZipFile(q, "a") as z:
        z.writestr("later.npy", _npy(np.arange(3.0)))
    assert load_map(q).weights.shape == (12, 4)


def test_save_rejects_non_som(tmp_path):
    with pytest.raises(TypeError, match="SOM"):
        save_map(np.zeros((4, 4)), tmp_path / "m.npz")


def test_shipped_map_loads():
    som = load_map(maps.default_map_path())
    assert (som.rows, som.cols) == (25, 25)
    assert som.config == SOMConfig()
    assert som.cone == SwingCone(45.0)
    assert som.threshold is not None and som.threshold > 0


def test_shipped_map_is_reproduced_by_its_command(tmp_path):
    """The README documents `jointlimit train --boundary-samples 20000 --boundary-patch 480
    --boundary-margin 0 -o models/default_map.npz`: the map comes back, to the digit on
    the kind of processor that made the shipped file, and as the same limiter on any
    other. The training is in float32, whose sums round differently where the processor's
    vector kernels differ (another BLAS kernel, fused multiply-adds): a few winners then
    change and some nodes
    settle up to a few degrees elsewhere (on one such machine 58 of 625 nodes, at most
    2.1 deg of rotation, with every judgment of 20000 swings the same)."""
    from jointlimit.cli import main

    out = tmp_path / "again.npz"
    argv = ["train", "--boundary-samples", "20000", "--boundary-patch", "480"]
    argv += ["--boundary-margin", "0", "-o", str(out)]
    assert main(argv) == 0
    fresh, shipped = load_map(out), load_map(maps.default_map_path())
    assert fresh.config == shipped.config and fresh.source == shipped.source
    assert fresh.boundary.margin_deg == shipped.boundary.margin_deg == 0.0
    assert fresh.boundary.patch == shipped.boundary.patch == 480
    moved = np.rad2deg(quat.geodesic_angle(fresh.weights, shipped.weights))
    assert moved.max() < 3.0  # rotation degrees
    assert fresh.threshold == pytest.approx(shipped.threshold, rel=1e-3)
    swings = uniform_cap_swings(SwingCone(), 20000, 0.0, np.deg2rad(60.0), np.random.default_rng(5))
    same = fresh.boundary.holds(swings) == shipped.boundary.holds(swings)
    assert same.mean() > 0.999
    if np.allclose(fresh.weights, shipped.weights, atol=1e-6, rtol=0.0):  # the same arithmetic
        assert fresh.threshold == pytest.approx(shipped.threshold, rel=1e-6)
        np.testing.assert_allclose(fresh.boundary.table, shipped.boundary.table, atol=1e-9)


def test_models_dir_is_the_repository_folder():
    assert (maps.models_dir() / maps.DEFAULT_MAP_NAME).is_file()
    assert Path(maps.default_map_path()).suffix == ".npz"


def test_saved_file_has_ordinary_permissions(small_map, tmp_path):
    import os

    p = save_map(small_map, tmp_path / "m.npz")
    mask = os.umask(0)
    os.umask(mask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~mask


def _with_entry(src: Path, dst: Path, key: str, data: bytes, method=zipfile.ZIP_STORED) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", method) as zout:
        for info in zin.infolist():
            if info.filename != f"{key}.npy":
                zout.writestr(info.filename, zin.read(info))
        zout.writestr(f"{key}.npy", data)
    return dst


def _npy(a) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def test_nested_json_in_config_or_source_is_refused(small_map, tmp_path):
    p = save_map(small_map, tmp_path / "m.npz")
    for key in ("config", "source"):
        bad = _with_entry(
            p, tmp_path / f"{key}.npz", key, _npy(np.array("[" * 50_000 + "]" * 50_000))
        )
        with pytest.raises(MapFileError, match=f"entry '{key}' is nested 50000 deep"):
            load_map(bad)


def test_inflated_qe_history_is_refused(small_map, tmp_path):
    """A small file whose qe_history inflates to 400 MB: refused before it is read."""
    import io

    p = save_map(small_map, tmp_path / "m.npz")

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": (50_000_000,)}
    )
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(p) as zin, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            if info.filename != "qe_history.npy":
                zout.writestr(info.filename, zin.read(info))
        with zout.open("qe_history.npy", "w") as f:
            f.write(buf.getvalue())
            for _ in range(400):
                f.write(b"\0" * 1_000_000)
    assert bomb.stat().st_size < 3_000_000
    with pytest.raises(MapFileError, match="inflate"):
        load_map(bomb)


def test_zero_d_and_wrong_shape_entries_are_refused(small_map, tmp_path):
    p = save_map(small_map, tmp_path / "m.npz")
    cases = [
        ("weights", np.array(1.0), "2-d float array"),
        ("grid", np.array(5), "grid must be two positive integers"),
        ("threshold", np.array([[0.1]]), "1-d float array"),
        ("config", np.array(["{}"]), "must be a string"),
        ("source", np.array("[1]"), "JSON object"),
    ]
    for key, value, message in cases:
        bad = _with_entry(p, tmp_path / f"{key}.npz", key, _npy(value))
        with pytest.raises(MapFileError, match=message):
            load_map(bad)


def _crafted_boundaries(path):
    """Maps whose boundary does not fit their weights or whose parameters are absurd:
    (changes, message) pairs."""
    a = _arrays(path)
    planes_zeroed = a["boundary"].copy()
    planes_zeroed[:, 7:] = 0.0  # T_PLANES: every facet a zero vector
    walled = a["boundary"].copy()
    walled[:, 6] = np.maximum(walled[:, 6], 1)  # T_NF
    walled[:, 7:11] = [1.0, 0.0, 0.0, 0.0]  # a first facet w <= 0: no canonical point
    pointlike = a["boundary"].copy()
    pointlike[:, 4:7] = [1.0, 0.0, 0.0]  # T_REACH cos 0, T_CHORD 0, no facets
    return [
        ({"weights": np.tile([100.0, 0.0, 0.0, 0.0], (len(a["weights"]), 1))}, "norms"),
        ({"weights": np.roll(a["weights"], 1, axis=0)}, "does not belong"),
        ({"boundary_params": np.array([1e9, 32.0])}, "margin"),
        ({"boundary_params": np.array([0.4, 1e300])}, "patch"),
        ({"boundary_params": np.array([0.4, 32.5])}, "patch"),
        ({"boundary": planes_zeroed}, "unit 4-vectors"),
        # the same rotations, negated: canonical inputs would all lie outside
        ({"weights": -a["weights"]}, "canonical"),
        ({"boundary": walled}, "hold none of their"),  # no piece holds anything
        ({"boundary": pointlike}, "chord out of range"),  # balls of radius 0
    ]


def test_a_boundary_must_belong_to_its_weights(small_map, tmp_path):
    """A crafted map whose weights and boundary disagree (the validity test would use
    one and the map's answer the other) or whose margin is absurd is refused."""
    src = tmp_path / "m.npz"
    save_map(small_map, src)
    assert small_map.boundary is not None
    load_map(src)  # as saved: fine
    for i, (changes, match) in enumerate(_crafted_boundaries(src)):
        bad = tmp_path / f"bad{i}.npz"
        bad.write_bytes(src.read_bytes())
        _rewrite(bad, **changes)
        with pytest.raises(MapFileError, match=match):
            load_map(bad)


@pytest.mark.parametrize("patterns", [0, 1, 7, 8.0, True])
def test_fit_cone_map_refuses_too_few_patterns(patterns):
    """One training swing gives a threshold of 0 and no boundary: refused, not saved."""
    from jointlimit.som.fit import fit_cone_map

    with pytest.raises(ValueError, match="patterns must be an integer >= 8"):
        fit_cone_map(patterns=patterns)


def test_boundary_patch_is_checked_before_the_training():
    with pytest.raises(SOMError, match="boundary_patch needs boundary_samples"):
        fit_cone_map(boundary_patch=100)
    for bad in (3, 5001, True, 100.0, "100"):
        with pytest.raises(SOMError, match="boundary_patch must be an integer from 4"):
            fit_cone_map(boundary_samples=5000, boundary_patch=bad)


def test_boundary_patch_sets_the_pieces_of_the_boundary(monkeypatch):
    from jointlimit.som import fit

    seen = {}

    def fake_fit(weights, data, *, patch, margin_deg):
        seen.update(n=len(data), patch=patch)
        return None

    monkeypatch.setattr(fit, "fit_boundary", fake_fit)
    small = SOMConfig(rows=4, cols=4, epochs=2)
    fit.fit_cone_map(patterns=100, config=small, boundary_samples=2000, boundary_patch=37)
    assert seen == {"n": 2000, "patch": 37}
    fit.fit_cone_map(patterns=100, config=small, boundary_samples=2000)
    assert seen == {"n": 2000, "patch": 64 * 2000 // 100}  # the default: scaled


def test_train_refuses_a_boundary_patch_it_cannot_use(tmp_path, capsys):
    from jointlimit.cli import main

    out = tmp_path / "m.npz"
    cases = [
        (["--boundary-patch", "480"], "needs --boundary-samples"),
        (["--boundary-samples", "400", "--boundary-patch", "480"], "more than the"),
        (["--boundary-samples", "400", "--boundary-patch", "3"], "--boundary-patch"),
    ]
    for extra, says in cases:
        assert main(["train", "--patterns", "100", *extra, "-o", str(out)]) == 2
        err = capsys.readouterr().err
        assert says in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()
