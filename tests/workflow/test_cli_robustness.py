"""The command line as a careful user meets it (issue 13): wrong files named in a one-line error (exit 2),
outputs checked before any work, no heavy imports before parsing, Ctrl-C, words and progress bars."""

import contextlib
import hashlib
import importlib
import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bayes_rmab.workflow import cli
from bayes_rmab.workflow.cli import EXIT_BAD_INPUT, EXIT_OK, main


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """A tiny simulated dataset and its VI posterior, through the CLI, with what the fit wrote on stderr
    (a StringIO: not a terminal, as when redirected to a file)."""
    folder = tmp_path_factory.mktemp("files")
    dataset, posterior = folder / "data.nc", folder / "posterior.nc"
    assert main(["simulate", "--out", str(dataset), "--arms", "5", "--trajectories", "1", "--horizon", "4",
                 "--budget", "2", "--quiet"]) == EXIT_OK
    with contextlib.redirect_stderr(io.StringIO()) as err, contextlib.redirect_stdout(io.StringIO()):
        code = main(["fit", str(dataset), "--out", str(posterior), "--method", "vi", "--steps", "50",
                     "--samples", "20"])
    assert code == EXIT_OK, err.getvalue()
    return dataset, posterior, err.getvalue()


@pytest.fixture(scope="module")
def files(fitted):
    return fitted[:2]


def one_line_error(capsys, *names):
    """The captured stderr: one line, naming every one of ``names``, and not a bug report."""
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "unexpected error" not in err and "Traceback" not in err, err
    for name in names:
        assert name in err, err
    return err


# ---------------------------------------------------------------------------------------------------
# a wrong file where a posterior or a dataset belongs


def _plain_netcdf(path):
    import numpy as np
    import xarray as xr

    xr.Dataset({"x": ("a", np.arange(3))}).to_netcdf(path, engine="h5netcdf")
    return path


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


def _truncated(source, path):
    data = source.read_bytes()
    return _write(path, data[: len(data) // 2])


@pytest.mark.parametrize("case", ["dataset", "plain netcdf", "netcdf3", "csv", "truncated", "empty"])
def test_wrong_file_as_posterior(files, tmp_path, capsys, case):
    dataset, posterior = files
    wrong = {
        "dataset": lambda: dataset,
        "plain netcdf": lambda: _plain_netcdf(tmp_path / "plain.nc"),
        # the classic format's magic number and an empty header (no dimensions, attributes or variables)
        "netcdf3": lambda: _write(tmp_path / "classic.nc", b"CDF\x01" + bytes(28)),
        "csv": lambda: _write(tmp_path / "logs.csv", b"id,week,state,called\nA,1,0,1\n"),
        "truncated": lambda: _truncated(posterior, tmp_path / "cut.nc"),
        "empty": lambda: _write(tmp_path / "empty.nc", b""),
    }[case]()
    says = {"dataset": "a bayes-rmab dataset", "plain netcdf": "NetCDF-4 file", "netcdf3": "NetCDF-3", "csv": "CSV",
            "truncated": "truncated", "empty": "empty"}[case]
    assert main(["summary", str(wrong)]) == EXIT_BAD_INPUT
    one_line_error(capsys, wrong.name, "not a posterior", says)
    out = tmp_path / "plan.csv"
    assert main(["plan", str(dataset), str(wrong), "--out", str(out), "--quiet"]) == EXIT_BAD_INPUT
    one_line_error(capsys, wrong.name, says)
    assert not out.exists()


def test_posterior_as_dataset_names_the_file(files, tmp_path, capsys):
    dataset, posterior = files
    assert main(["fit", str(posterior), "--out", str(tmp_path / "p.nc"), "--quiet"]) == EXIT_BAD_INPUT
    one_line_error(capsys, posterior.name, "attribute 'format' is missing", "a bayes-rmab posterior", "ingest")
    # the two arguments of report swapped: the first one read is named
    assert main(["report", str(posterior), str(dataset), "--out", str(tmp_path / "r.html"), "--quiet"]) == 2
    one_line_error(capsys, posterior.name, "a bayes-rmab posterior")


def test_plain_netcdf_and_csv_as_dataset_name_the_file(tmp_path, capsys):
    plain = _plain_netcdf(tmp_path / "plain.nc")
    assert main(["fit", str(plain), "--out", str(tmp_path / "p.nc"), "--quiet"]) == EXIT_BAD_INPUT
    one_line_error(capsys, "plain.nc", "not a bayes-rmab dataset")
    text = tmp_path / "table.csv"
    text.write_text("id,week\n1,2\n")
    assert main(["fit", str(text), "--out", str(tmp_path / "p.nc"), "--quiet"]) == EXIT_BAD_INPUT
    one_line_error(capsys, "table.csv", "CSV")


@pytest.fixture()
def beneficiaries(tmp_path):
    path = tmp_path / "beneficiaries.csv"
    path.write_text("id,risk_group\nA,low\nB,high\n")
    return path


@pytest.mark.parametrize("week", ["99999999999999999999999", "-99999999999999999999999", "1e30"])
def test_week_beyond_64_bits(tmp_path, beneficiaries, capsys, week):
    logs = tmp_path / "logs.csv"
    logs.write_text(f"id,week,state,called\nA,1,0,1\nB,1,1,0\nA,{week},0,1\nB,2,1,0\n")
    assert main(["ingest", str(logs), str(beneficiaries), "--out", str(tmp_path / "d.nc"), "--quiet"]) == 2
    one_line_error(capsys, "logs.csv", "row 4", "'week'", "out of range")


def test_semicolon_csv_suggests_the_delimiter(tmp_path, beneficiaries, capsys):
    logs = tmp_path / "logs.csv"
    logs.write_text("id;week;state;called\nA;1;0;1\nB;1;1;0\nA;2;0;1\nB;2;1;0\n")
    assert main(["ingest", str(logs), str(beneficiaries), "--out", str(tmp_path / "d.nc"), "--quiet"]) == 2
    one_line_error(capsys, "logs.csv", "separated by semicolons", "comma-separated")


def test_one_week_names_the_file(tmp_path, beneficiaries, capsys):
    logs = tmp_path / "logs.csv"
    logs.write_text("id,week,state,called\nA,1,0,1\nB,1,1,0\n")
    assert main(["ingest", str(logs), str(beneficiaries), "--out", str(tmp_path / "d.nc"), "--quiet"]) == 2
    one_line_error(capsys, str(logs), "two weeks")


# ---------------------------------------------------------------------------------------------------
# outputs checked before any work


@pytest.fixture()
def no_work(monkeypatch):
    """Every command replaced by one that fails the test: an output error must stop before it starts."""
    def refuse(args):
        raise AssertionError(f"the {args.command} command ran although its output cannot be written")

    for name in cli._COMMANDS:
        monkeypatch.setitem(cli._COMMANDS, name, refuse)


def _commands(dataset, posterior, logs, beneficiaries, out):
    return {
        "simulate": ["simulate", "--out", str(out)],
        "ingest": ["ingest", str(logs), str(beneficiaries), "--out", str(out)],
        "fit": ["fit", str(dataset), "--out", str(out), "--method", "nuts"],
        "report": ["report", str(dataset), str(posterior), "--out", str(out)],
        "plan": ["plan", str(dataset), str(posterior), "--out", str(out)],
    }


@pytest.mark.parametrize("command", ["simulate", "ingest", "fit", "report", "plan"])
def test_missing_output_folder_found_first(files, tmp_path, beneficiaries, no_work, capsys, command):
    dataset, posterior = files
    out = tmp_path / "no such folder" / "out.nc"
    argv = _commands(dataset, posterior, beneficiaries, beneficiaries, out)[command]
    assert main(argv + ["--quiet"]) == EXIT_BAD_INPUT
    one_line_error(capsys, "no such folder", "does not exist")


def _read_only_folder(tmp_path):
    if os.geteuid() != 0:
        folder = tmp_path / "read-only"
        folder.mkdir()
        folder.chmod(0o555)
        return folder
    # root may write anywhere but where the file system refuses: sysfs takes no new files
    probe = Path("/sys") / f".probe-{os.getpid()}"
    try:
        probe.touch()
    except OSError:
        return Path("/sys")
    probe.unlink()
    pytest.skip("no folder that this user cannot write in")


def test_demo_folder_under_a_read_only_one_found_first(tmp_path, no_work, capsys):
    folder = _read_only_folder(tmp_path)
    assert main(["demo", "--out", str(folder / "demo" / "out"), "--quiet"]) == EXIT_BAD_INPUT
    one_line_error(capsys, str(folder), "cannot write")


@pytest.mark.parametrize("command", ["simulate", "fit", "plan"])
def test_unwritable_output_folder_found_first(files, tmp_path, no_work, capsys, command):
    dataset, posterior = files
    folder = _read_only_folder(tmp_path)
    out = folder / "out.nc"
    argv = _commands(dataset, posterior, dataset, dataset, out)[command]
    assert main(argv + ["--quiet"]) == EXIT_BAD_INPUT
    one_line_error(capsys, str(folder), "cannot write")
    assert not out.exists()


@pytest.mark.parametrize("command", ["ingest", "fit", "report", "plan"])
def test_output_equal_to_input_refused_even_with_force(files, tmp_path, beneficiaries, no_work, capsys, command):
    dataset, posterior = files
    logs = tmp_path / "logs.csv"
    logs.write_text("id,week,state,called\nA,1,0,1\nB,1,1,0\n")
    before = {path: digest(path) for path in (dataset, posterior, logs, beneficiaries)}
    victim = {"ingest": logs, "fit": dataset, "report": posterior, "plan": dataset}[command]
    # another spelling of the same path: the check compares files, not strings
    out = os.path.join(str(victim.parent), ".", victim.name)
    argv = _commands(dataset, posterior, logs, beneficiaries, out)[command]
    assert main(argv + ["--force", "--quiet"]) == EXIT_BAD_INPUT
    one_line_error(capsys, victim.name, "also an input", "even with --force")
    assert {path: digest(path) for path in before} == before


def test_report_out_must_not_be_its_csv(files, tmp_path, no_work, capsys):
    dataset, posterior = files
    assert main(["report", str(dataset), str(posterior), "--out", str(tmp_path / "r.csv"), "--quiet"]) == 2
    one_line_error(capsys, "r.csv", "HTML")


# ---------------------------------------------------------------------------------------------------
# start-up: parsing and input errors before JAX


def _heavy_modules_after(code):
    probe = f"import sys\n{code}\nprint(sorted(m for m in ('jax', 'numpyro', 'arviz') if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip().splitlines()[-1]


def test_help_and_input_errors_import_no_jax(tmp_path):
    assert _heavy_modules_after("from bayes_rmab.workflow.cli import main\nassert main(['--help']) == 0") == "[]"
    assert _heavy_modules_after("from bayes_rmab.workflow.cli import main\nassert main(['fit', '--help']) == 0") == "[]"
    missing = tmp_path / "missing.nc"
    argv = ["fit", str(missing), "--out", str(tmp_path / "p.nc")]
    code = f"from bayes_rmab.workflow.cli import main\nassert main({argv!r}) == 2"
    assert _heavy_modules_after(code) == "[]"


def test_lazy_package_keeps_its_public_surface():
    import bayes_rmab

    assert set(bayes_rmab.__all__) == set(bayes_rmab._MODULE_OF)
    for name in bayes_rmab.__all__:
        assert getattr(bayes_rmab, name) is getattr(importlib.import_module(bayes_rmab._MODULE_OF[name]), name)
    import bayes_rmab.core.whittle  # noqa: F401: the submodule of the same name must not hide the function

    from bayes_rmab import whittle
    assert callable(whittle) and whittle.__module__ == "bayes_rmab.core.whittle"
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        bayes_rmab.nothing  # noqa: B018


# ---------------------------------------------------------------------------------------------------
# Ctrl-C


def test_remove_temporaries_removes_unfinished_writes(tmp_path):
    """What the interrupt thread calls before os._exit: no temporary is left, and the write then fails."""
    from bayes_rmab.core import files

    with pytest.raises(FileNotFoundError):
        with files.atomic_path(tmp_path / "posterior.nc") as temporary:
            temporary.write_text("half a file")
            files.remove_temporaries()
            assert not temporary.exists()
    assert list(tmp_path.iterdir()) == [] and not files._TEMPORARIES


def _sigint_blocked(pid):
    """Whether process ``pid`` blocks SIGINT (the CLI's interrupt thread has started), or None off Linux."""
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                if line.startswith("SigBlk:"):
                    return bool(int(line.split()[1], 16) & (1 << (signal.SIGINT - 1)))
    except OSError:
        return None
    return None


@pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="POSIX signals")
@pytest.mark.parametrize("when", ["importing", "fitting"])
def test_ctrl_c_exits_130_and_leaves_no_file(files, tmp_path, when):
    """A real NUTS fit through the program, sent SIGINT while it imports JAX or while it fits (the
    interrupt used to be swallowed by JAX's gc callback, or the process segfaulted at exit)."""
    dataset, _ = files
    out = tmp_path / "posterior.nc"
    # far more draws than can finish before the interrupt
    argv = [sys.executable, "-m", "bayes_rmab.workflow.cli", "fit", str(dataset), "--out", str(out), "--method", "nuts",
            "--chains", "2", "--warmup", "100000", "--samples", "100000"]
    # SIGINT at its default disposition: a test run started in the background by a shell without job
    # control ignores SIGINT, the child would inherit that, and the CLI then (rightly) keeps ignoring it.
    # An ignored signal is inherited through exec, a handled one starts at its default: so a handler
    # here while the child starts (not a preexec_fn, which runs JAX's fork hooks in a threaded process)
    ignored = signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        if when == "importing":  # just after the CLI handles Ctrl-C: JAX takes seconds to import after that
            deadline = time.monotonic() + 30
            while _sigint_blocked(child.pid) is False and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.5)
        else:
            for line in child.stderr:
                if "fitting model" in line:
                    break
            time.sleep(2.0)  # compiling or sampling
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=60)
    finally:
        child.kill()
    assert child.returncode == 130, err
    assert "bayes-rmab: interrupted" in err and "Traceback" not in err and "Exception ignored" not in err, err
    assert not out.exists()
    assert not [path.name for path in tmp_path.iterdir() if path.name.endswith(".tmp")]


# ---------------------------------------------------------------------------------------------------
# words


def test_count_agrees_with_the_number():
    assert [cli._count(n, "beneficiary") for n in (0, 1, 2)] == ["0 beneficiaries", "1 beneficiary", "2 beneficiaries"]
    assert cli._count(1, "trajectory") == "1 trajectory" and cli._count(3, "trajectory") == "3 trajectories"
    assert cli._count(2, "day") == "2 days" and cli._count(2, "chain") == "2 chains"


@pytest.fixture(scope="module")
def csvs(tmp_path_factory):
    from bayes_rmab.workflow.cohort import demo_cohort, write_demo_csvs

    cohort = demo_cohort(0, n_per_group=(3, 3, 3), budget=2, weeks=6, current_rule="weighted")
    return write_demo_csvs(tmp_path_factory.mktemp("csv"), cohort, 1)


def test_flags_named_as_flags(csvs, tmp_path, capsys):
    logs, beneficiaries = csvs
    base = ["ingest", str(logs), str(beneficiaries), "--out", str(tmp_path / "d.nc"), "--quiet"]
    assert main(base + ["--budget", "0"]) == EXIT_BAD_INPUT
    one_line_error(capsys, "--budget must be a positive integer")
    assert main(base + ["--move-from", "nobody"]) == EXIT_BAD_INPUT
    err = one_line_error(capsys, "--move-from 'nobody' is not a risk group", "low")
    assert "move_from" not in err
    assert main(base + ["--segment-weeks", "4"]) == EXIT_BAD_INPUT  # 6 weeks are not a multiple of 4
    assert "move_from" not in one_line_error(capsys, "--segment-weeks 4")
    assert main(["simulate", "--out", str(tmp_path / "s.nc"), "--arms", "3", "--budget", "4"]) == EXIT_BAD_INPUT
    one_line_error(capsys, "--budget 4", "--arms")


def test_singular_and_plural_in_the_summaries(csvs, tmp_path, capsys):
    logs, beneficiaries = csvs
    assert main(["ingest", str(logs), str(beneficiaries), "--out", str(tmp_path / "d.nc"), "--budget", "2",
                 "--quiet"]) == EXIT_OK
    out = capsys.readouterr().out
    assert "9 beneficiaries, 6 weeks" in out and "1 expert trajectory of 6 weeks" in out and "(ies)" not in out
    assert main(["simulate", "--out", str(tmp_path / "s.nc"), "--arms", "3", "--budget", "1", "--trajectories", "1",
                 "--horizon", "3", "--quiet"]) == EXIT_OK
    out = capsys.readouterr().out
    assert "1 trajectory of 3 steps" in out and "trajectories" not in out


@pytest.mark.parametrize("where", ["before", "after"])
def test_quiet_before_or_after_the_command(tmp_path, capsys, where):
    command = ["simulate", "--out", str(tmp_path / "s.nc"), "--arms", "3", "--budget", "1", "--horizon", "3"]
    argv = ["-q", *command] if where == "before" else [*command, "-q"]
    assert main(argv) == EXIT_OK
    captured = capsys.readouterr()
    assert captured.err == "" and "wrote" in captured.out
    assert main([*command, "--force"]) == EXIT_OK  # and without it, progress
    assert "simulating" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------
# progress bars


def test_no_progress_bars_when_stderr_is_not_a_terminal(fitted):
    err = fitted[2]
    assert "fitting model" in err  # the steps are still told
    assert "it/s" not in err and "%|" not in err and "\r" not in err, err


@pytest.mark.parametrize("flags", [["--epochs", "0"], ["--samples", "-1"], ["--chains", "0", "--method", "nuts"]])
def test_bad_numbers_found_before_jax(files, tmp_path, flags):
    dataset, _ = files
    argv = ["fit", str(dataset), "--out", str(tmp_path / "p.nc"), *flags]
    code = f"from bayes_rmab.workflow.cli import main\nassert main({argv!r}) == 2"
    assert _heavy_modules_after(code) == "[]"


@pytest.mark.parametrize("error", ["xla", "python", "import"])
def test_an_allocation_that_fails_is_said_as_out_of_memory(files, tmp_path, monkeypatch, capsys, error):
    """Under an address-space limit an allocation fails in the process (XLA's RESOURCE_EXHAUSTED,
    MemoryError, a library that cannot be mapped) instead of the kernel killing it: one line saying so and what memory there is, not a bug
    report.  The error is raised by the fit itself here (a real limit would depend on this machine)."""
    import jax

    def exhausted(*args, **kwargs):
        if error == "xla":
            raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 4000000000 bytes.")
        if error == "import":  # what scipy's lazy import said at N = 10^6 under a 6 GiB cap
            raise ImportError("/x/_sparsetools.so: failed to map segment from shared object")
        raise MemoryError()

    monkeypatch.setattr("bayes_rmab.inference.fitting.fit", exhausted)
    dataset, _ = files
    assert main(["fit", str(dataset), "--out", str(tmp_path / "p.nc"), "--method", "vi", "--quiet"]) == cli.EXIT_ERROR
    err = one_line_error(capsys, "bayes-rmab fit: error: out of memory", "GiB")
    assert error != "xla" or "allocating 4000000000 bytes" in err
