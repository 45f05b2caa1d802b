"""Every command end to end on small settings, and user errors without tracebacks."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jointlimit.cli import main
from jointlimit.som.evaluate import METRIC_KEYS
from jointlimit.som.maps import load_map, models_dir

SMALL = ["--grid", "5", "--epochs", "30", "--patterns", "300"]


@pytest.fixture(scope="module")
def small_map(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "small.npz"
    assert main(["train", *SMALL, "--half-angle", "30", "-o", str(path)]) == 0
    return path


def test_train_writes_a_loadable_map_and_summary(tmp_path, capsys):
    out = tmp_path / "sub" / "m.npz"
    assert (
        main(
            [
                "train",
                *SMALL,
                "--update",
                "minibatch",
                "--batch-size",
                "64",
                "--seed",
                "3",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    line = capsys.readouterr().out.strip()
    assert "quantization error" in line and " s " in line and str(out) in line
    som = load_map(out)
    assert (som.rows, som.cols) == (5, 5)
    assert som.config.update == "minibatch" and som.config.batch_size == 64
    assert som.config.seed == 3 and som.cone.half_angle_deg == 45.0


def test_evaluate_json_has_contract_keys(small_map, capsys):
    assert main(["evaluate", str(small_map), "--json", "--test-patterns", "400"]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in (
        "mse",
        "mse_valid",
        "mse_invalid",
        "angle_err_deg_mean",
        "angle_err_deg_p95",
        "needless_correction_rate",
        "residual_violation_deg_max",
    ):
        assert isinstance(res[key], float) and np.isfinite(res[key]), key
    assert res["cone_half_angle_deg"] == 30.0
    assert res["test_patterns"] == 400


@pytest.mark.parametrize("method", ["discrete", "average", "weighted", "geometric"])
def test_evaluate_each_method(small_map, capsys, method):
    assert (
        main(
            [
                "evaluate",
                str(small_map),
                "--method",
                method,
                "--nodes",
                "2",
                "--test-patterns",
                "200",
                "--json",
            ]
        )
        == 0
    )
    res = json.loads(capsys.readouterr().out)
    assert res["method"] == method and res["mse"] > 0


def test_evaluate_cone_is_exact(small_map, capsys):
    assert (
        main(["evaluate", str(small_map), "--method", "cone", "--json", "--test-patterns", "200"])
        == 0
    )
    res = json.loads(capsys.readouterr().out)
    assert res["limiter"] == "cone"
    assert res["mse"] < 1e-20 and res["needless_correction_rate"] == 0.0


def test_evaluate_all_table_and_json(small_map, capsys):
    assert main(["evaluate", str(small_map), "--method", "all", "--test-patterns", "200"]) == 0
    table = capsys.readouterr().out
    for name in ("cone", "discrete", "average-2", "weighted-2", "geometric-topological-2"):
        assert name in table
    assert (
        main(
            [
                "evaluate",
                str(small_map),
                "--method",
                "all",
                "--json",
                "--mode",
                "bisect",
                "--test-patterns",
                "200",
            ]
        )
        == 0
    )
    res = json.loads(capsys.readouterr().out)
    assert {r["limiter"] for r in res["results"]} >= {"cone", "discrete (bisect)"}
    assert all(set(METRIC_KEYS) <= set(r) for r in res["results"])


def test_evaluate_defaults_to_the_shipped_map(capsys):
    assert main(["evaluate", "--method", "discrete", "--test-patterns", "100", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["map"].endswith("default_map.npz")


def test_plot_writes_png(small_map, tmp_path, capsys):
    out = tmp_path / "map.png"
    assert main(["plot", str(small_map), "-o", str(out), "--arrows", "5"]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["map.png"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["evaluate", "nowhere.npz"], "no such map file"),
        (["plot", "nowhere.npz", "-o", "x.png"], "no such map file"),
    ],
)
def test_user_errors_are_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_corrupt_map_is_a_user_error(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    assert main(["evaluate", str(bad)]) == 2
    assert "not a readable" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--half-angle", "0", "-o", "x.npz"],
        ["train", "--half-angle", "nan", "-o", "x.npz"],
        ["train", "--grid", "0", "-o", "x.npz"],
        ["train", "--update", "sometimes", "-o", "x.npz"],
        ["train"],
        ["evaluate", "--method", "magic"],
        ["evaluate", "--nodes", "-1"],
    ],
)
def test_bad_options_exit_2(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "error" in err and err.count("\n") == 1 and "Traceback" not in err


def test_console_entry_point_runs_as_a_module(small_map):
    cone = [str(small_map), "--method", "cone", "--test-patterns", "100"]
    good, bad = (
        subprocess.Popen(  # both at once
            [sys.executable, "-m", "jointlimit", "evaluate", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for args in (cone, ["missing.npz"])
    )
    out, err = good.communicate(timeout=120)
    assert good.returncode == 0, err
    assert "cone" in out
    _, err = bad.communicate(timeout=120)
    assert bad.returncode == 2 and "Traceback" not in err


# ------------------------------------------------------------------ signals (subprocess)
def _handlers_installed(pid: int) -> bool:
    """True once the command's own handlers are in place: SIGTERM is caught (bit 15 of
    SigCgt), which plain Python start-up does not do."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    except OSError:
        pass
    return False


def _interrupted_train(folder, delay: float, signum: int) -> dict:
    out = folder / "m.npz"
    # `python -m jointlimit train ...` with SIGINT handled as from a terminal (a test run
    # started in the background inherits SIGINT ignored, which the command respects)
    start = (
        "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "sys.argv[0] = 'jointlimit'; runpy.run_module('jointlimit', run_name='__main__')"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", start, "train", *SMALL, "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    t0 = time.monotonic()
    while proc.poll() is None and not _handlers_installed(proc.pid):
        if time.monotonic() - t0 > 120:
            break
        time.sleep(0.005)
    sent = False
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        proc.send_signal(signum)
        sent = True
    _, err = proc.communicate(timeout=180)
    return {
        "sent": sent,
        "code": proc.returncode,
        "err": err,
        "tmp": [p.name for p in folder.iterdir() if p.name.endswith(".tmp")],
        "out": out,
    }


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_random_sigints_during_train_exit_130_cleanly(tmp_path):
    """SIGINT at seeded random times (start-up, JAX compiling, training, saving): exit
    130, one line on stderr, no traceback, no temporary file, no half-written map."""
    import concurrent.futures

    n = int(os.environ.get("JOINTLIMIT_SIGINT_RUNS", "12"))
    rng = np.random.default_rng(2026)
    delays = rng.uniform(0.0, 6.0, n)
    folders = [tmp_path / f"run{i}" for i in range(n)]
    for f in folders:
        f.mkdir()
    with concurrent.futures.ThreadPoolExecutor(4) as ex:
        runs = list(
            ex.map(
                lambda a: _interrupted_train(*a, signal.SIGINT), zip(folders, delays, strict=True)
            )
        )
    interrupted = [r for r in runs if r["sent"]]
    assert len(interrupted) >= n // 2, "most signals should land before the run ends"
    for r in runs:
        assert r["tmp"] == [], r
        assert "Traceback" not in r["err"], r["err"]
        if r["out"].exists():  # the map was renamed into place before the signal
            load_map(r["out"])
    for r in interrupted:
        assert r["code"] in (130, 0), r  # 0: the run ended between the wait and the signal
        if r["code"] == 130:
            assert r["err"].count("\n") == 1 and "interrupted (SIGINT)" in r["err"], r["err"]
    assert sum(r["code"] == 130 for r in interrupted) >= n // 2


def test_sigterm_exits_143_and_removes_temporaries(tmp_path):
    r = _interrupted_train(tmp_path, 0.5, signal.SIGTERM)
    assert r["sent"] and r["code"] == 143, r
    # (the suffix where the signal landed once the output was pending: under load the
    # command may still be starting up 0.5 s after its handlers are in)
    said = "jointlimit train: interrupted (SIGTERM)"
    assert r["err"].strip() in (said, said + "; unfinished outputs removed"), r
    assert r["tmp"] == [] and not r["out"].exists()


# ------------------------------------------------------------------ bounded options
@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--grid", "3000", "-o", "x.npz"],
        ["train", "--seed", str(2**63), "-o", "x.npz"],
        ["train", "--seed", "-1", "-o", "x.npz"],
        ["train", "--patterns", "10000000000", "-o", "x.npz"],
        ["train", "--patterns", "1", "-o", "x.npz"],
        ["train", "--epochs", "10000000000", "-o", "x.npz"],
        ["train", "--sigma0", "1e308", "-o", "x.npz"],
        ["train", "--from", "r.csv", "--limb-axis", "0,0,0", "-o", "x.npz"],
        ["train", "--limb-axis", "1,2", "-o", "x.npz"],
        ["train", "-o", ""],
        ["evaluate", "--test-patterns", "10000000000"],
        ["plot", "--arrows", "10000000000", "-o", "x.png"],
        ["plot", "-o", ""],
        ["simulate", "--steps", "10000000000"],
        ["simulate", "--neutral", "0,0,0,0"],
        ["simulate", "--log", ""],
        ["compare", "--seeds", "10000000000"],
        ["compare", "--steps", "1"],
        ["assist", "--out", ""],
        ["poses", "x.csv", "--cone", "1e308"],
        ["poses", ""],
    ],
)
def test_out_of_bound_options_are_one_line_errors(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: argument" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("argv", "prefix"),
    [
        (["compare", "--bogus"], "jointlimit compare: error: unrecognized arguments: --bogus"),
        (["simulate", "--frob", "2"], "jointlimit simulate: error: unrecognized arguments"),
        (["banana"], "jointlimit: error: argument COMMAND: invalid choice"),
        (["--bogus"], "jointlimit: error:"),
    ],
)
def test_usage_errors_name_the_subcommand_they_were_given_to(argv, prefix, capsys):
    """argparse reports a word no subcommand took from the top parser; the line still
    names the subcommand, as every other usage error of that subcommand does."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(prefix) and err.count("\n") == 1, err


def test_bounds_table_is_what_the_parser_applies():
    from jointlimit import cli

    train = cli.build_parser()._subparsers._group_actions[0].choices["train"]
    by_dest = {a.dest: a for a in train._actions}
    for dest in ("grid", "patterns", "epochs", "seed", "sigma0", "holdout", "limb_axis"):
        assert by_dest[dest].type is cli.BOUNDS[dest], dest
    assert by_dest["output"].type is cli.BOUNDS["path"]


# ------------------------------------------------------------------ outputs
def test_plot_writes_the_format_its_suffix_names(small_map, tmp_path, capsys):
    pdf, svg = tmp_path / "map.pdf", tmp_path / "map.svg"
    assert main(["plot", str(small_map), "-o", str(pdf), "--arrows", "2"]) == 0
    assert pdf.read_bytes()[:5] == b"%PDF-"
    assert main(["plot", str(small_map), "-o", str(svg), "--arrows", "2"]) == 0
    assert b"<svg" in svg.read_bytes()[:2000]
    assert main(["plot", str(small_map), "-o", str(tmp_path / "map.txt")]) == 2
    assert "must end in .png or .pdf or .svg" in capsys.readouterr().err
    assert not (tmp_path / "map.txt").exists()


def test_output_paths_that_cannot_be_written_are_refused_before_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    fifo = tmp_path / "fifo.npz"
    os.mkfifo(fifo)
    cases = [
        (["train", *SMALL, "-o", str(blocker / "m.npz")], "not a folder"),
        (["train", *SMALL, "-o", str(tmp_path)], "folder"),
        (["train", *SMALL, "-o", str(fifo)], "a FIFO; not replacing it"),
        (["train", *SMALL, "-o", str(tmp_path / "m.png")], "must end in .npz"),
        (["compare", "--out", str(blocker), "--steps", "20", "--seeds", "1"], "not a folder"),
        (["simulate", "--log", str(tmp_path / "l.npz"), "--render", str(blocker / "r.png")], ""),
        (["reproduce", "--out", str(blocker), "--from-points", str(blocker)], "not a folder"),
    ]
    for argv, message in cases:
        t0 = time.monotonic()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
        assert time.monotonic() - t0 < 60  # refused up front, not after the work
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo.npz", "file"]


def test_a_249_character_map_name_is_written(tmp_path, capsys):
    out = tmp_path / ("m" * 245 + ".npz")
    assert main(["train", "--grid", "3", "--epochs", "3", "--patterns", "50", "-o", str(out)]) == 0
    assert load_map(out).rows == 3
    assert [p.name for p in tmp_path.iterdir()] == [out.name]


def test_points_file_missing_columns_is_a_user_error(tmp_path, capsys):
    p = tmp_path / "points.csv"
    p.write_text("sweep,x,series\na,1,b\n")
    assert main(["reproduce", "--from-points", str(p), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "missing columns seed, mse, mse_raw" in err and err.count("\n") == 1
    assert not (tmp_path / "r").exists()


def test_an_internal_bug_is_not_reported_as_a_user_error(monkeypatch, capsys):
    from jointlimit import cli

    def broken(args):
        raise ValueError("a bug, not the user's mistake")

    monkeypatch.setattr(cli, "cmd_evaluate", broken)
    with pytest.raises(ValueError, match="a bug"):
        main(["evaluate"])
    monkeypatch.setattr(cli, "cmd_evaluate", lambda args: open("/nonexistent/x.npz"))
    assert main(["evaluate"]) == 2  # OSError on a named path: the user's
    assert "/nonexistent/x.npz" in capsys.readouterr().err


def test_simulate_log_and_render_are_committed_together(tmp_path, monkeypatch, capsys):
    """A render that fails leaves the old log as it was: both files, or neither."""
    from jointlimit.experiments import report

    log, png = tmp_path / "run.npz", tmp_path / "worst.png"
    log.write_bytes(b"old log")
    monkeypatch.setattr(report, "render_worst", lambda runs, path: False)
    argv = ["simulate", "--steps", "20", "--log", str(log), "--render", str(png)]
    assert main(argv) == 2
    assert "could not render" in capsys.readouterr().err
    assert log.read_bytes() == b"old log" and not png.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz"]
    assert main(["simulate", "--steps", "20", "--log", str(log)]) == 0
    assert log.read_bytes() != b"old log"


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_in_the_middle_of_a_save_removes_its_temporary(tmp_path, signum):
    """The signal lands while a map's temporary file is half written (deterministic)."""
    code = f"""
import os, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
from jointlimit import cli
from jointlimit.files import atomic_output, output_set
cli._RUNNING[0] = "jointlimit train"
with cli._signals(), output_set():
    with atomic_output(sys.argv[1] + "/a.npz") as f:
        f.write(b"complete")
    with atomic_output(sys.argv[1] + "/m.npz") as f:
        f.write(b"half")
        f.flush()
        os.kill(os.getpid(), {int(signum)})
        time.sleep(30)
print("not reached")
"""
    (tmp_path / "m.npz").write_bytes(b"old map")
    proc = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 128 + signum, proc.stderr
    name = signal.Signals(signum).name
    assert proc.stderr == f"jointlimit train: interrupted ({name}); unfinished outputs removed\n"
    assert proc.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]  # no temporaries, no a.npz
    assert (tmp_path / "m.npz").read_bytes() == b"old map"


# ------------------------------------------------------- signals from the very start
#: The console script exactly as pip writes it (``[project.scripts]``).
_CONSOLE = "import sys; from jointlimit._entry import main; sys.exit(main())"
_SIGINT_DEFAULT = "import _signal; _signal.signal(_signal.SIGINT, _signal.SIG_DFL); "


def _interpreter_start_up(code: int, err: str) -> bool:
    """A signal that landed before Python ran any of the project's code: no handler yet
    (killed by the signal, nothing said), inside Python's own ``site`` import, or on the
    console script's first line, before its import of ``jointlimit`` began (the
    traceback has no frame in the package)."""
    if "init_import_site" in err:
        return True
    return code == -signal.SIGINT and f"jointlimit{os.sep}" not in err


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_sigint_in_the_first_moments_of_start_up_is_one_line(tmp_path):
    """Seeded SIGINTs in the first 0.7 s of ``jointlimit train`` (imports of NumPy, JAX
    and the project; no waiting for handlers): each run ends 130 (or 0) with one line and
    no traceback. The interpreter's own first ~20 ms, before any project code runs, are
    beyond any program's reach and not counted, but must be rare."""
    rng = np.random.default_rng(20261215)
    delays = rng.uniform(0.0, 0.7, 20)
    counted = 0
    for i, delay in enumerate(delays):
        folder = tmp_path / f"run{i}"
        folder.mkdir()
        # SIGINT as from a terminal, whatever this test run inherited: the child resets it
        # itself (a preexec_fn would fork through JAX's fork hook, which this process may
        # have loaded)
        proc = subprocess.Popen(
            [sys.executable, "-c", _SIGINT_DEFAULT + _CONSOLE, "train", "--grid", "10"]
            + ["--epochs", "200", "-o", str(folder / "x.npz")],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=180)
        if _interpreter_start_up(proc.returncode, err):
            continue
        counted += 1
        assert proc.returncode in (130, 0), (delay, proc.returncode, err)
        assert "Traceback" not in err, (delay, err)
        if proc.returncode == 130:
            assert err.count("\n") == 1 and "interrupted (SIGINT)" in err, (delay, err)
        assert not [p for p in folder.iterdir() if p.name.endswith(".tmp")]
    assert counted >= 15


def test_importing_the_package_loads_nothing_costly():
    code = (
        "import sys, jointlimit as jl; heavy = [m for m in ('numpy', 'mujoco', 'jax', "
        "'numba', 'matplotlib') if m in sys.modules]; print(heavy); "
        "jl.JointLimits, jl.SwingCone, jl.quaternion.multiply; "
        "[getattr(jl, n) for n in jl.__all__]; "
        "exec(''.join(f'from jointlimit import {n}\\n' for n in jl.__all__)); print('ok')"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("\n")[:2] == ["[]", "ok"]


def test_a_signal_after_the_outputs_are_written_still_says_so(tmp_path):
    """The map is in place and the command has returned; the signal lands while the
    process ends (an exit function sends it): the status is the signal's, with one line.
    (SIGTERM and SIGINT, one process each, run side by side.)"""
    procs = {}
    for signum in (signal.SIGTERM, signal.SIGINT):
        code = (
            "import atexit, os, signal, sys, time; "
            "signal.signal(signal.SIGINT, signal.default_int_handler); "
            f"atexit.register(lambda: (os.kill(os.getpid(), {int(signum)}), time.sleep(30))); "
            "from jointlimit._entry import main; main()"
        )
        out = tmp_path / f"m{int(signum)}.npz"
        procs[signum] = (
            subprocess.Popen(
                [sys.executable, "-c", code, "train", *SMALL, "-o", str(out)],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            ),
            out,
        )
    for signum, (proc, out) in procs.items():
        stdout, stderr = proc.communicate(timeout=180)
        assert proc.returncode == 128 + signum, stderr
        name = signal.Signals(signum).name
        assert stderr == f"jointlimit train: interrupted ({name})\n"
        assert "trained 5x5 map" in stdout
        load_map(out)


# ------------------------------------------------- values and paths refused up front
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["train", "--from", "r.npy", "--limb-axis", "1e308,1e308,1e308", "-o", "m.npz"],
            "too long to normalise",
        ),
        (["poses", "r.npy", "--cone", "45", "--limb-axis", "1e200,0,0"], "too long"),
        (["simulate", "--limb-axis", "1e308,1e308,1e308"], "the limb axis is too long"),
        (["simulate", "--neutral", "1e308,1e308,0,0"], "neutral orientation is too long"),
        (["simulate", "--neutral", "1e-10,0,0,0"], "must not be zero"),
        (["train", "--limb-axis", "1,0,0", "-o", "m.npz"], "--limb-axis: only with --from"),
        (["train", "--grid", "1", "-o", "m.npz"], "--grid: 1 must be from 2"),
        (["simulate", "--joints", "+"], "2-3 hinge names joined by +"),
        (["compare", "--joints", "a,,b"], "an empty name between commas"),
        (["simulate", "--limiter", ""], "--limiter: empty"),
        (["simulate", "--limiter", "{tmp}"], "is a folder, not a map file"),
        (["evaluate", "/dev/zero"], "/dev/zero: is a character device, not a map file"),
        (["simulate", "--model", "/dev/null"], "is a character device, not a model file"),
        (["simulate", "--model", "{tmp}"], "is a folder, not a model file"),
        (["poses", "{tmp}", "--cone", "45"], "is a folder, not a pose file"),
        (["compare", "--scenarios", "", "--out", "{tmp}/c"], "no scenario named in ''"),
        (["compare", "--limiters", " , ", "--out", "{tmp}/c"], "no limiter named"),
        (["compare", "--scenarios", "held_push,,held_push", "--out", "{tmp}/c"], "empty scenario"),
        (["compare", "--limiters", "cone, ", "--out", "{tmp}/c"], "an empty limiter name"),
        (["ranges", "--make-shoulder-maps", "{tmp}/d", "--out", "{tmp}/e"], "drop --out"),
        (["ranges", "--make-shoulder-maps", "{tmp}/afile"], "is a file, not a folder"),
        # (they said "must end in .npz", which they do)
        (["train", "-o", "{tmp}/.npz"], ".npz: the file name is only its suffix"),
        (["plot", "-o", "{tmp}/.PNG"], ".PNG: the file name is only its suffix"),
    ],
)
def test_bad_values_and_paths_are_refused_in_one_line(argv, message, tmp_path, capsys, monkeypatch):
    """Each is refused before any work (no training, no simulation), in one line."""
    from jointlimit.experiments import ranges, runner

    monkeypatch.chdir(tmp_path)
    np.save(tmp_path / "r.npy", np.tile([1.0, 0.0, 0.0, 0.0], (20, 1)))
    (tmp_path / "afile").write_text("x")
    monkeypatch.setattr(runner, "run", lambda *a, **k: pytest.fail("simulated"))
    monkeypatch.setattr(ranges, "make_shoulder_maps", lambda *a, **k: pytest.fail("trained"))
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert "[Errno" not in err and "no such" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "r.npy"]


def test_plot_refuses_data_for_a_cone_map(small_map, tmp_path, capsys):
    out = tmp_path / "p.png"
    argv = ["plot", str(small_map), "-o", str(out), "--data", str(tmp_path / "nosuch.npy")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--data: only for a map learned from a recording" in err and err.count("\n") == 1
    assert not out.exists()


def test_simulate_refuses_a_log_of_composite_joints_before_simulating(
    monkeypatch, capsys, tmp_path
):
    from jointlimit import cli
    from jointlimit.experiments import runner

    class Setup:  # what build_setup gives for a hinge shoulder group
        composites = [type("CJ", (), {"name": "s1+s2"})()]

    monkeypatch.setattr("jointlimit.experiments.setups.build_setup", lambda *a, **k: Setup())
    monkeypatch.setattr(runner, "run", lambda *a, **k: pytest.fail("simulated"))
    log = tmp_path / "x.npz"
    assert cli.main(["simulate", "--joints", "s1+s2", "--log", str(log)]) == 2
    err = capsys.readouterr().err
    assert "composite joints (s1+s2) are not logged" in err and not log.exists()


def test_compare_says_when_it_could_not_render(tmp_path, monkeypatch, capsys):
    from jointlimit.experiments import compare

    monkeypatch.setattr(compare, "render_worst", lambda runs, path: False)
    argv = ["compare", "--steps", "20", "--seeds", "1", "--scenarios", "random_swings"]
    assert main([*argv, "--limiters", "none", "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr()
    assert "(no worst_poses.png: MuJoCo cannot render here" in out.out and out.err == ""


def test_every_subpackage_name_is_public_at_the_top():
    """What each layer exports is importable from ``jointlimit`` itself (a few constants
    and a helper stay in their layer by name)."""
    import jointlimit as jl
    from jointlimit import geometry, poses, runtime, som

    kept_below = {"SOM_MODES", "TWIST_MODES", "orthonormal_basis"}
    for sub in (geometry, som, runtime, poses):
        missing = set(sub.__all__) - set(jl.__all__) - kept_below
        assert not missing, (sub.__name__, sorted(missing))


def test_signed_comma_lists_need_no_equals_sign(capsys):
    """``--twist-range -20,20`` (a value starting with a minus sign) reads as
    ``--twist-range=-20,20``; argparse alone takes it for an option and refuses it."""
    from jointlimit.cli import _join_signed

    assert _join_signed(["simulate", "--twist-range", "-20,20", "--steps", "5"]) == [
        "simulate",
        "--twist-range=-20,20",
        "--steps",
        "5",
    ]
    assert _join_signed(["--limb-axis", "-1,0,0"]) == ["--limb-axis=-1,0,0"]
    assert _join_signed(["--swing", "--json"]) == ["--swing", "--json"]  # not a value
    argv = ["simulate", "--limiter", "swingtwist", "--swing", "30,40", "--twist-range", "-20,20"]
    assert main([*argv, "--steps", "20", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 20
    assert main(["simulate", "--limiter", "swingtwist", "--swing", "-30,40", "--steps", "5"]) == 2
    assert "--swing must be two" in capsys.readouterr().err


def test_simulate_refuses_a_map_that_cannot_judge(tmp_path, capsys):
    """A map with neither a threshold nor a boundary: one line naming the file."""
    from jointlimit.som.maps import default_map_path, save_map

    som = load_map(default_map_path())
    bare = save_map(
        type(som)(weights=som.weights, config=som.config, source=som.source), tmp_path / "b.npz"
    )
    assert main(["simulate", "--limiter", str(bare), "--steps", "5"]) == 2
    err = capsys.readouterr().err
    assert str(bare) in err and "neither a validity threshold" in err and "Traceback" not in err
    # poses --map and compare --map alike (they gave the library's words, no file, and
    # Python arguments: "pass threshold=... or use mode='target'")
    csv = tmp_path / "p.csv"
    csv.write_text("time,joint,w,x,y,z\n0,j,1,0,0,0\n0.1,j,0,1,0,0\n")
    for argv in (
        ["poses", str(csv), "--map", str(bare)],
        ["compare", "--map", str(bare), "--seeds", "1", "--steps", "10", "--no-render",
         "--limiters", "som_geometric", "--out", str(tmp_path / "c")],
    ):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--map {bare}: this map has neither" in err, err
        assert "threshold=" not in err


@pytest.mark.parametrize("timestep", ["0", "-0.001", "nan", "inf"])
@pytest.mark.parametrize("command", ["simulate", "compare"])
def test_a_model_whose_timestep_no_run_can_use_is_one_line(
    command, timestep, tmp_path, capsys, monkeypatch
):
    """MuJoCo compiles these timesteps; the scenarios then divided by zero or failed in
    an eigen-solver, with a traceback and status 1."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "m.xml").write_text(
        f'<mujoco><option timestep="{timestep}"/><worldbody><body name="a">'
        '<joint name="b" type="ball"/><geom type="capsule" size="0.05" fromto="0 0 0 0 0 -0.3"/>'
        "</body></worldbody></mujoco>"
    )
    extra = ["--steps", "50"] if command == "simulate" else ["--seeds", "1", "--out", "c"]
    assert main([command, "--model", "m.xml", *extra]) == 2
    err = capsys.readouterr().err
    *warned, last = err.splitlines()  # MuJoCo warns of a NaN in the XML: passed on
    assert last.startswith(f"jointlimit {command}: error: ") and "Traceback" not in err, err
    assert f"m.xml: the model's timestep is {float(timestep):g}" in last, err
    assert all(": warning: MuJoCo: XML contains a 'NaN'" in w for w in warned), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.xml"]


@pytest.mark.parametrize(
    "attribute,value", [("damping", "inf"), ("damping", "nan"), ("damping", "-1e30"),
                        ("frictionloss", "inf")]
)  # fmt: skip
def test_a_model_with_dof_values_no_run_can_use_is_one_line(attribute, value, tmp_path, capsys):
    """MuJoCo compiles an infinite, NaN or negative damping; the drive's inertia test then
    refused the model as 'singular mass matrix: give the bodies inertia' (which they
    have). The dof and the value are named instead."""
    xml = (models_dir() / "arm.xml").read_text()
    assert 'damping="1.0"' in xml
    model = tmp_path / "m.xml"
    model.write_text(xml.replace('damping="1.0"', f'{attribute}="{value}"', 1))
    assert main(["simulate", "--model", str(model), "--steps", "10"]) == 2
    *warned, last = capsys.readouterr().err.splitlines()
    assert all(": warning: MuJoCo: XML contains a 'NaN'" in w for w in warned)
    assert f"m.xml: dof 0 (joint 'shoulder') has {attribute} {float(value):g}" in last, last
    assert "singular" not in last


@pytest.mark.filterwarnings("default:Inertia matrix is too close to singular:UserWarning")
@pytest.mark.parametrize("command", ["simulate", "compare"])
def test_a_model_whose_mass_matrix_is_singular_is_one_line(command, tmp_path, capsys, monkeypatch):
    """A hinge and a ball joint in one body, no armature: MuJoCo compiles it (warning
    that the inertia is near singular), and the drive scales' inverse ended in
    LinAlgError (a traceback, status 1); MuJoCo's warning was said twice."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "hb.xml").write_text(
        '<mujoco><worldbody><body name="a"><joint name="h" type="hinge" axis="0 1 0"/>'
        '<joint name="b" type="ball"/><geom type="capsule" size="0.05" fromto="0 0 0 0 0 -0.3"/>'
        "</body></worldbody></mujoco>"
    )
    extra = ["--steps", "50"] if command == "simulate" else ["--seeds", "1", "--out", "c"]
    assert main([command, "--model", "hb.xml", *extra]) == 2
    *warned, last = capsys.readouterr().err.splitlines()
    assert last.startswith(f"jointlimit {command}: error: hb.xml: the model's mass matrix")
    assert len(warned) == 1 and "Inertia matrix is too close to singular" in warned[0], warned
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hb.xml"]


# ------------------------------------------------- standard streams closed or full
@pytest.mark.parametrize("where", ["stdout closed", "stdout full", "stderr closed", "stderr full"])
def test_closed_or_full_standard_streams_end_in_the_commands_status_not_a_traceback(where):
    """With stdout closed every command ended in an AttributeError traceback (status 1,
    even --version); on a full device the last print raised OSError (a traceback); with
    stderr closed or full a user error exited 1, its line printed to stdout or not at
    all. Now the closed descriptor is /dev/null, a lost report is one line on stderr
    with status 2, and a user error is status 2 whatever stderr is."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    fd = 1 if where.startswith("stdout") else 2
    full = where.endswith("full")

    def run(*words):
        # the shell closes or replaces the descriptor (a preexec_fn would fork this
        # process, where JAX's threads may run)
        plumb = f"{fd}>&-" if not full else f"{fd}>/dev/full"
        return subprocess.run(
            ["sh", "-c", f'exec "$0" "$@" {plumb}', sys.executable, "-c", _CONSOLE, *words],
            stdout=subprocess.PIPE if fd == 2 else None,
            stderr=subprocess.PIPE if fd == 1 else None,
            timeout=300,
            check=False,
        )

    version = run("--version")
    bad = run("evaluate", "no-such-map.npz")
    assert bad.returncode == 2
    if fd == 1:
        assert version.returncode == (2 if full else 0)
        assert b"Traceback" not in version.stderr and b"Traceback" not in bad.stderr
        if full:
            assert (
                version.stderr
                == b"jointlimit: error: cannot write to standard output: No space left on device\n"
            )
        assert bad.stderr.count(b"\n") == 1 and b"no-such-map.npz" in bad.stderr
    else:
        assert version.returncode == 0 and b"jointlimit" in version.stdout
        assert bad.stdout == b""  # the error line goes nowhere else


# ------------------------------------------------------------- names that are odd
def test_file_names_with_mathtext_or_bytes_that_are_not_utf8(small_map, tmp_path, capsys):
    """A map named ``m$\\frac{$.npz`` (mathtext matplotlib cannot parse) or with a byte
    that is not UTF-8 (a legal Linux name) made plot end in a traceback; the title now
    draws the name as written. MuJoCo cannot open a model by a name that is not UTF-8:
    simulate/compare/assist said so in a TypeError traceback, now in one line."""
    import shutil

    odd = os.fsdecode(b"m\xff.npz")
    for name in ("m$\\frac{$.npz", odd):
        path = tmp_path / name
        shutil.copyfile(small_map, path)
        out = tmp_path / f"{len(name)}.png"
        assert main(["plot", str(path), "-o", str(out)]) == 0
        assert out.stat().st_size > 1000
    from jointlimit.plot import literal_text

    assert literal_text(odd) == "m\\xff.npz" and literal_text("a$b") == "a\\$b"
    model = tmp_path / os.fsdecode(b"arm\xff.xml")
    shutil.copyfile(models_dir() / "arm.xml", model)
    capsys.readouterr()
    assert main(["simulate", "--model", str(model), "--steps", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "arm\\xff.xml" in err and "not valid UTF-8" in err


def test_a_swingtwist_limiter_on_a_cone_too_narrow_for_it_is_one_line(tmp_path, capsys):
    """Without --swing the swing-twist limiter takes the run's cone (--half-angle, or the
    map's), which may be below the 0.01 degrees it needs: the refusal named swing_deg, a
    Python argument nobody gave; it names the cone and the ways out."""
    tiny = tmp_path / "tiny.npz"
    assert main(["train", *SMALL, "--half-angle", "0.001", "-o", str(tiny)]) == 0
    capsys.readouterr()
    runs = (
        ["simulate", "--limiter", "swingtwist", "--half-angle", "0.001", "--steps", "5"],
        ["compare", "--map", str(tiny), "--limiters", "swingtwist", "--seeds", "1",
         "--steps", "5", "--no-render", "--out", str(tmp_path / "c")],
    )  # fmt: skip
    for argv in runs:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "swing_deg" not in err, err
        assert "from the run's 0.001° cone, below the 0.01° it needs" in err, err
    assert not (tmp_path / "c").exists()
    assert main([*runs[0][:5], "--swing", "5,5", "--steps", "5"]) == 0


def test_evaluate_judges_a_map_with_a_boundary_and_no_threshold(tmp_path, capsys):
    """evaluate --mode bisect refused a map with a learned boundary but no threshold ("no
    calibrated threshold"), which poses and simulate judge by its boundary; it judges
    it alike now, and refuses a map with neither."""
    import dataclasses

    from jointlimit.som.maps import default_map_path, save_map

    som = load_map(default_map_path())
    only = save_map(dataclasses.replace(som, threshold=None), tmp_path / "only.npz")
    argv = ["evaluate", str(only), "--mode", "bisect", "--twist", "free", "--json"]
    assert main([*argv, "--test-patterns", "300"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["residual_violation_deg_max"] == 0.0 and out["needless_correction_rate"] == 0.0
    bare = save_map(dataclasses.replace(som, threshold=None, boundary=None), tmp_path / "b.npz")
    assert main(["evaluate", str(bare), "--mode", "bisect"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "neither a calibrated threshold nor a learned boundary" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "{map}"],
        ["simulate", "--limiter", "{map}", "--steps", "5"],
        ["plot", "{map}", "-o", "{tmp}/p.png"],
        ["poses", "{tmp}/r.npy", "--map", "{map}", "--out", "{tmp}/o"],
    ],
)
def test_more_runner_ups_than_the_map_has_are_refused_naming_the_map(
    argv, small_map, tmp_path, capsys
):
    """A 5x5 map answers with at most 24 runner-ups: ``--nodes 30`` names the map and the
    option, before any work and with nothing written."""
    np.save(tmp_path / "r.npy", np.tile([1.0, 0.0, 0.0, 0.0], (20, 1)))
    args = [a.replace("{map}", str(small_map)).replace("{tmp}", str(tmp_path)) for a in argv]
    assert main([*args, "--method", "average", "--nodes", "30"]) == 2
    err = capsys.readouterr().err
    assert f"--nodes 30: {small_map} has only 25 nodes" in err, err
    assert "give --nodes 24 or fewer" in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.npy"]
    assert main([*args, "--method", "average", "--nodes", "24"]) == 0


def test_a_file_name_that_is_not_utf8_prints_on_a_strict_utf8_stdout(tmp_path):
    """With PYTHONIOENCODING=utf-8 (strict), poses wrote its outputs and then died in
    its last print (UnicodeEncodeError, exit 1) on a name that is not UTF-8."""
    import os
    import subprocess
    import sys

    name = os.fsdecode(b"x\xff.npy")
    np.save(tmp_path / name, np.tile([1.0, 0.0, 0.0, 0.0], (10, 1)))
    env = {**os.environ, "PYTHONIOENCODING": "utf-8"}
    out = subprocess.run(
        [sys.executable, "-m", "jointlimit", "poses", name, "--cone", "45", "--out", "o"],
        cwd=tmp_path, env=env, capture_output=True,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(b"x\\xff.npy (poses)")
