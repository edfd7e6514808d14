"""`python -m jaxpose.train` as a user meets it: Ctrl-C and SIGTERM stop at a step boundary
(or during the first compile) with one line and exit code 130, leaving no unfinished
checkpoint; --resume without a checkpoint is an error naming the workdir (--resume-or-start
starts a new run there); a resumed run's metrics.jsonl holds every step once."""

import errno
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import namedtuple
from pathlib import Path

import pytest
from conftest import REPO, cli_error, subprocess_env, train_overrides

from jaxpose import train

INTERRUPTED = re.compile(
    r"interrupted at step (\d+); last checkpoint step (\d+|none); continue with (\S+)"
)
# PPN alone: no MARN iteration, a step that compiles faster
FAST = ["train.train_iterations=0", "train.checkpoint_every=2"]
STALE = {"split": "train", "L_total": -1.0}  # a row the runs below must drop


def _start(root, workdir, steps, *args):
    """A training subprocess; its stdout / stderr go to files beside the workdir."""
    cmd = [sys.executable, "-m", "jaxpose.train", "--config", "configs/tiny"]
    cmd += ["--workdir", str(workdir), *train_overrides(root, steps), *args]
    out = open(f"{workdir}.out", "w")  # closed by _finish
    err = open(f"{workdir}.err", "w")
    proc = subprocess.Popen(cmd, cwd=REPO, env=subprocess_env(), stdout=out, stderr=err, text=True)
    proc.logs = (out, err)
    return proc


def _wait_for(proc, ready, what, timeout=900):
    deadline = time.time() + timeout
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"the run ended (rc {proc.returncode}) before {what}:\n{_tail(proc)}")
        if time.time() > deadline:
            proc.kill()
            pytest.fail(f"no {what} in {timeout} s")
        time.sleep(0.05)


def _finish(proc, timeout):
    """Wait for the process; returns (rc, seconds it took, stdout, stderr)."""
    t0 = time.time()
    try:
        rc = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"still running {timeout} s after the signal (a hang):\n{_tail(proc)}")
    for f in proc.logs:
        f.close()
    out, err = (Path(f.name).read_text() for f in proc.logs)
    return rc, time.time() - t0, out, err


def _tail(proc):
    for f in proc.logs:
        f.flush()
    return "\n".join(Path(f.name).read_text()[-2000:] for f in proc.logs)


def _rows(workdir):
    path = workdir / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _logged(workdir, step):
    """Whether a running run has logged `step` (its last line may be half written)."""
    path = workdir / "metrics.jsonl"
    return path.is_file() and f'"step": {step}, "split": "train"' in path.read_text()


def _unfinished(workdir):
    return sorted(p.name for p in workdir.rglob("*orbax-checkpoint-tmp*"))


def _steps_on_disk(workdir):
    return sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())


def test_ctrl_c_at_a_step_then_sigterm_while_resumed_compiles(tiny_dataset_root, tmp_path):
    """One workdir, two processes (start-up ~30 s each on 2 cores; the first step of the first
    comes from the persistent compile cache after the first session).

    1. --resume-or-start on a workdir without checkpoints starts a new run, dropping the rows
       left there; SIGINT once step 3 is logged: exit 130 within seconds, the one line, the
       checkpoint it names on disk, no unfinished one.
    2. --resume from it drops the rows logged after that checkpoint (and a line cut short), so
       no step appears twice; SIGTERM while its first step compiles ends it at once.
    """
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text(json.dumps({"step": 1, **STALE}) + "\n")
    proc = _start(tiny_dataset_root, run, 200, *FAST, "--resume-or-start")
    _wait_for(proc, lambda: _logged(run, 3), "logged step 3")
    proc.send_signal(signal.SIGINT)
    rc, took, out, err = _finish(proc, timeout=120)
    print(f"SIGINT -> exit in {took:.1f} s")
    assert rc == 130, err[-3000:]
    lines = [ln for ln in (out + err).splitlines() if INTERRUPTED.search(ln)]
    assert len(lines) == 1, lines
    m = INTERRUPTED.fullmatch(lines[0])
    assert m and m[3] == "--resume", lines[0]
    n, last = int(m[1]), int(m[2])
    assert "compiling the first train step" in out and "resumed" not in out
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert _unfinished(run) == []
    assert last == _steps_on_disk(run)[-1] and 2 <= last <= n, (n, last)
    rows = _rows(run)
    assert [r["step"] for r in rows] == list(range(1, n + 1))  # the stale row 1 dropped
    assert took < 30, f"{took:.0f} s from the signal to the exit"

    # rows past the checkpoint, as a run killed between a checkpoint and the next logs them
    with (run / "metrics.jsonl").open("a") as f:
        f.write(json.dumps({"step": last + 1, **STALE}) + "\n" + '{"step": ')
    # another learning rate: a step not in the persistent cache, so it is still compiling
    proc = _start(tiny_dataset_root, run, 200, *FAST, "train.learning_rate=0.000123", "--resume")
    log = tmp_path / "run.out"
    _wait_for(proc, lambda: "compiling" in log.read_text(), "the 'compiling' line")
    proc.send_signal(signal.SIGTERM)
    rc, took, out, err = _finish(proc, timeout=60)
    print(f"SIGTERM -> exit in {took:.1f} s")
    assert rc == 130, err[-3000:]
    assert f"resumed from step {last}" in out
    lines = [ln for ln in (out + err).splitlines() if INTERRUPTED.search(ln)]
    want = f"interrupted at step {last}; last checkpoint step {last}; continue with --resume"
    assert lines == [want], (out + err)[-3000:]
    assert [r["step"] for r in _rows(run)] == list(range(1, last + 1))
    assert _unfinished(run) == [] and _steps_on_disk(run)[-1] == last
    assert took < 15, f"{took:.0f} s from the signal to the exit"


def test_resume_without_a_checkpoint_is_an_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--help"])
    assert e.value.code == 0
    assert "--resume-or-start" in capsys.readouterr().out

    for workdir, ckpts in (
        (tmp_path / "typo", None),
        (tmp_path / "killed", "0.orbax-checkpoint-tmp"),
    ):
        if ckpts:  # a run killed during its first save: no finished step
            (workdir / "checkpoints" / ckpts).mkdir(parents=True)
        with pytest.raises(SystemExit) as e:
            train.main(["--config", "configs/tiny", "--workdir", str(workdir), "--resume"])
        assert e.value.code == 2
        msg = capsys.readouterr().err
        assert str(workdir) in msg and "no checkpoint" in msg and "--resume-or-start" in msg, msg
        assert workdir.exists() == bool(ckpts)  # nothing created for a mistyped --workdir
        assert not (workdir / "config.json").exists()


def test_signals_set_the_flag_then_the_default_returns():
    """The first SIGINT / SIGTERM sets the flag and puts back the system default (a second one
    ends the process); the handlers from before return on exit. A stop abandons a long call
    without waiting for it."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for signum in before:
        stop = train.StopRequest()
        with train.stop_on_signals(stop):
            assert signal.getsignal(signal.SIGINT) not in (before[signal.SIGINT], signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            for _ in range(100):  # Python runs the handler at the next bytecode boundary
                if stop.signum is not None:
                    break
                time.sleep(0.01)
            assert stop.signum == signum
            assert signal.getsignal(signal.SIGINT) == signal.SIG_DFL
            assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
        assert {s: signal.getsignal(s) for s in before} == before

    stop, release = train.StopRequest(), threading.Event()
    threading.Timer(0.2, lambda: setattr(stop, "signum", signal.SIGINT)).start()
    t0 = time.time()
    assert train.unless_stopped(lambda: release.wait(30), stop) is None
    assert time.time() - t0 < 5
    release.set()
    assert train.unless_stopped(lambda: 7, train.StopRequest()) == 7
    with pytest.raises(ZeroDivisionError):
        train.unless_stopped(lambda: 1 / 0, train.StopRequest())


def test_interrupted_line():
    assert str(train.TrainingInterrupted(0, None, thread_running=True)) == (
        "interrupted at step 0; last checkpoint step none; continue with --resume-or-start"
    )
    assert str(train.TrainingInterrupted(7, 6, thread_running=False)) == (
        "interrupted at step 7; last checkpoint step 6; continue with --resume"
    )


def test_drop_rows_after(tmp_path):
    path = tmp_path / "metrics.jsonl"
    assert train.drop_rows_after(path, 3) == 0 and not path.exists()
    rows = [
        {"step": s, "split": sp}
        for s, sp in ((1, "train"), (2, "train"), (2, "eval"), (3, "train"))
    ]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + "\n" + '{"step": 4}\n{"st')
    assert train.drop_rows_after(path, 2) == 3
    assert [json.loads(x) for x in path.read_text().splitlines()] == rows[:3]
    assert train.drop_rows_after(path, 2) == 0


# ----------------------------------------------------------------------------- setup errors


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--config", "configs/tiny", "train.stepz=3"], "'train.stepz' (did you mean 'train.st"),
        (["--config", "configs/tiyn"], "config 'configs/tiyn' not found"),
        (["--config", "configs/tiny", "data.augment=2"], "data.augment: expected a boolean"),
    ],
)
def test_train_cli_config_errors(capsys, argv, needle):
    from jaxpose import train

    err = cli_error(capsys, train.main, argv)
    assert needle in err, err


@pytest.mark.parametrize(
    "overrides, needle",
    [
        (["data.dataset=lm", "data.root={tmp}/nowhere"], "nowhere"),
        (["train.init_from={tmp}/no_weights"], "no_weights"),
    ],
)
def test_train_cli_setup_errors_are_one_line(capsys, tmp_path, tiny_dataset_root, overrides,
                                             needle):  # fmt: skip
    """Bad data / pretrained-weight paths found while a run is set up: one line, no traceback."""
    from jaxpose import train

    extra = [o.format(tmp=tmp_path) for o in overrides]
    argv = ["--config", "configs/tiny", "--workdir", str(tmp_path / "run"),
            *train_overrides(tiny_dataset_root, 1), *extra]  # fmt: skip
    err = cli_error(capsys, train.main, argv)
    assert needle in err and "Traceback" not in err, err


# ----------------------------------------------------------------------------- workdirs


def test_workdir_that_is_a_file_fails_before_training(tmp_path):
    from jaxpose import train

    blocked = tmp_path / "run.txt"
    blocked.write_text("a file")
    data_root = tmp_path / "never_generated"
    with pytest.raises(SystemExit, match=r"workdir .*run.txt is a file, not a folder"):
        train.main(["--config", "configs/tiny", "--workdir", str(blocked),
                    f"data.root={data_root}"])  # fmt: skip
    assert not data_root.exists()  # failed before any data was generated
    with pytest.raises(SystemExit, match=r"workdir .*run.txt/sub is not writable"):
        train.check_workdir(blocked / "sub")


def test_unwritable_workdir(tmp_path, monkeypatch):
    from jaxpose import train

    def refuse(self, data):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(Path, "write_bytes", refuse)
    with pytest.raises(SystemExit, match=r"workdir .*ro_run is not writable: .*Permission denied"):
        train.check_workdir(tmp_path / "ro_run")


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root ignores modes")
def test_read_only_workdir(tmp_path):
    from jaxpose import train

    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    with pytest.raises(SystemExit, match=r"workdir .*ro/run is not writable"):
        train.check_workdir(ro / "run")


def test_full_disk_workdir(tmp_path, monkeypatch):
    from jaxpose import train

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(train.shutil, "disk_usage", lambda p: usage(2**40, 2**40, 10 * 2**20))
    with pytest.raises(SystemExit, match=r"workdir .*: only 10 MiB free, need >= 200 MiB"):
        train.check_workdir(tmp_path / "run")
