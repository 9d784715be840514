"""The README as a new user runs it (issue 25): every flag it names exists where it says, the signature
it shows is `fit`'s, its code blocks parse, and (slow) every block runs, in order, twice for the Python
ones.

Which block runs where: the install line of "Two commands" is not run (the suite runs inside the
installed package) and neither is its `pytest` block (this suite) nor the signature block (checked
against `inspect.signature`).  Every other block fits a model or uses the quick start's problem, so
`test_readme_blocks_run` is `slow` (about 10 minutes on 2 busy cores): ``pytest -m slow tests/test_readme.py``.
"""

from __future__ import annotations

import contextlib
import inspect
import io
import os
import re
import shlex
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
COMMANDS = ("demo", "simulate", "ingest", "fit", "summary", "report", "plan", "review-next", "add-reviews")
FLAG = re.compile(r"(?<![\w=-])--[a-z][a-z0-9-]*")
SCRIPT = re.compile(r"\b((?:examples|benchmarks|docs)/[\w/]+\.py|\b\w+\.py)\b")


def code_blocks() -> list[tuple[str, str]]:
    """(language, text) of every fenced block, in order."""
    return re.findall(r"^```(\w*)\n(.*?)^```", README.read_text(encoding="utf-8"), flags=re.S | re.M)


def paragraphs() -> list[str]:
    """The README's prose outside fenced blocks, cut at blank lines and at list items."""
    text = re.sub(r"^```.*?^```", "\n\n", README.read_text(encoding="utf-8"), flags=re.S | re.M)
    return [part for part in re.split(r"\n\s*\n|\n(?=\s*(?:[*-]|\d+\.) )", text) if part.strip()]


def help_flags() -> dict[str, set[str]]:
    """{command: the flags its --help lists}; "" is the program's own (--version, --quiet, ...)."""
    from bayes_rmab.workflow.cli import main

    flags = {}
    for command in ("", *COMMANDS):
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main([command, "--help"] if command else ["--help"]) == 0
        options = out.getvalue().split("options:", 1)[1]
        flags[command] = {flag for line in options.splitlines() if re.match(r"\s{2}-", line)
                          for flag in FLAG.findall(line.split("  ")[1] if "  " in line.strip() else line)}
    return flags


def script_flags(name: str) -> set[str] | None:
    """The flags a script's argparse defines (its add_argument literals), or None for no such script."""
    candidates = [ROOT / name] if "/" in name else [ROOT / folder / name for folder in ("examples", "benchmarks", "docs")]
    for path in candidates:
        if path.is_file():
            return set(re.findall(r"""["'](--[a-z][a-z0-9-]*)["']""", path.read_text(encoding="utf-8")))
    return None


def mentions(text: str):
    """(where, flag) for every flag in ``text`` (a code span or a block's command line), ``where`` the
    bayes-rmab command or the script it belongs to, or None when the text names neither."""
    where = None
    for token in re.finditer(r"bayes-rmab\s+(?:-\S+\s+)*(\w[\w-]*)|" + SCRIPT.pattern + "|" + FLAG.pattern, text):
        if token[0].startswith("bayes-rmab"):
            where = ("command", token[1])
        elif token[0].endswith(".py"):
            where = ("script", token[0])
        else:
            yield where, token[0]


def test_readme_flags_exist_in_help():
    """Every flag of a `bayes-rmab CMD` (or `python script.py`) span or block line is in that command's
    --help (that script's argparse); a bare flag span belongs to the last command or script named in
    its paragraph, or, with none, must be some command's (a reader tries it on bayes-rmab)."""
    commands = help_flags()
    everywhere = set().union(*commands.values())
    spans = [span for paragraph in paragraphs() for span in _spans(paragraph)]
    spans += [line for language, text in code_blocks() if language in ("bash", "") for line in _lines(text)]
    wrong = []
    for span, context in spans:
        for where, flag in mentions(span):
            where = where or context
            if where is None:
                ok = flag in everywhere
            elif where[0] == "command":
                ok = where[1] in commands and flag in commands[where[1]] | commands[""]
            else:
                defined = script_flags(where[1])
                ok = defined is not None and flag in defined
            if not ok:
                wrong.append(f"{flag} ({where[1] if where else 'no command named'}): {' '.join(span.split())[:80]}")
    assert not wrong, "flags the README names that do not exist there:\n" + "\n".join(wrong)


def _spans(paragraph: str):
    """The paragraph's code spans, each with the command or script named before it in the paragraph."""
    context = None
    for span in re.findall(r"`([^`]+)`", paragraph):
        yield span, context
        for where, _ in mentions(span + " --x"):  # the span's own command or script carries on
            context = where or context
        if span.startswith(COMMANDS) and FLAG.search(span):  # `demo --quick --method nuts`
            context = ("command", span.split()[0])


def _lines(block: str):
    for line in block.replace("\\\n", " ").splitlines():
        yield line.split(" # ")[0], None


def test_readme_fit_signature_is_fits():
    import bayes_rmab as br
    from bayes_rmab.inference.methods import METHODS

    shown = next(text for language, text in code_blocks() if language == "python" and text.startswith("br.fit(data"))
    parts = []
    for parameter in inspect.signature(br.fit).parameters.values():
        if parameter.kind is parameter.KEYWORD_ONLY and "*" not in parts:
            parts.append("*")
        default = parameter.default
        if default is parameter.empty:
            parts.append(parameter.name)
            continue
        if any(default == settings() for settings in METHODS.values()):
            default = f"br.{type(default).__name__}()"
        else:
            default = repr(default)
        parts.append(f"{parameter.name}={default}")
    def plain(text):
        return "".join(text.split()).replace("'", '"')

    assert plain(shown) == plain(f"br.fit({', '.join(parts)})")


def test_readme_code_blocks_parse():
    """Python blocks compile; every bayes-rmab command line of a bash block parses (flags, choices)."""
    from bayes_rmab.workflow.cli import build_parser

    for language, text in code_blocks():
        if language == "python" and not text.startswith("br.fit(data"):  # the signature is not code
            compile(text, "README.md", "exec")
        for line, _ in _lines(text) if language == "bash" else ():
            for command in re.findall(r"bayes-rmab\s[^&;|]*", line):
                with contextlib.redirect_stderr(io.StringIO()) as err:
                    try:
                        build_parser().parse_args(shlex.split(command)[1:])
                    except SystemExit:
                        pytest.fail(f"README: {command!r} does not parse: {err.getvalue().strip()}")


# ---------------------------------------------------------------------------------------------------
# running every block (slow: they fit models)


def runnable_blocks():
    """(language, text) in order, with the install and the test-suite blocks left out; the first block's
    demo command kept (`bayes-rmab demo --out demo`, after the install's `&&`)."""
    blocks = []
    for language, text in code_blocks():
        if language == "python" and text.startswith("br.fit(data"):
            continue  # the signature, not code to run
        if language == "bash" and text.strip() == "pytest":
            continue
        if language == "bash" and "pip install" in text:
            text = text.rsplit("&&", 1)[1].strip() + "\n"
        blocks.append((language, text))
    return blocks


DRIVER = textwrap.dedent('''
    import json, subprocess, sys, time
    blocks, runs = json.load(open(sys.argv[1])), int(sys.argv[2])
    for run in range(runs):
        namespace = {"__name__": "__main__"}
        for number, (language, text) in enumerate(blocks):
            if language == "bash" and run:
                continue  # the commands refuse existing outputs without --force, as the README says
            started = time.perf_counter()
            print(f"=== run {run + 1}, block {number + 1} ({language})", flush=True)
            if language == "python":
                exec(compile(text, f"README block {number + 1}", "exec"), namespace)
            else:
                print(text, flush=True)
                subprocess.run(["bash", "-euo", "pipefail", "-c", text], check=True)
            print(f"=== block {number + 1}: {time.perf_counter() - started:.0f} s", flush=True)
''')


@pytest.mark.slow
def test_readme_blocks_run(tmp_path):
    """Every block, in order, in a fresh folder, as a new user runs them: the Python blocks in one session
    (they share names), and then all of them again in the same process, which must work too."""
    import json

    blocks = runnable_blocks()
    (tmp_path / "blocks.json").write_text(json.dumps(blocks))
    (tmp_path / "driver.py").write_text(DRIVER)
    environment = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    environment.pop("XLA_FLAGS", None)
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "driver.py", "blocks.json", "2"], cwd=tmp_path, env=environment,
                          capture_output=True, text=True, timeout=3600)
    print(*(line for line in done.stdout.splitlines() if line.startswith("=== ")), sep="\n")
    print(f"all blocks, Python ones twice: {time.perf_counter() - started:.0f} s")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    out = done.stdout
    assert out.count("method: NUTS (100 beneficiaries; VI is used above 1,000)") == 3  # Python twice, the CLI's fit
    assert len(re.findall(r"stopped after \d+ epochs: (?:gradient|loss)", out)) == 2  # the DF-IRL kernel converged
    assert out.count("one value per decision step") == 2  # the quick start's pointwise layout, as the README says
    cli = next(part for part in out.split("=== run 1, block ") if "cli_fit" in part and "(bash)" in part[:20])
    summary = cli[cli.index("reward differences (each state's"):]
    assert summary.rindex("rewards[") < summary.index("verdict:")  # summary: the table first, the verdict last
    for name in ("demo/plan.csv", "python_fit/report.csv", "python_fit/plan.csv", "cli_fit/plan.csv",
                 "cli_fit/report.html", "quickstart.nc"):
        assert (tmp_path / name).is_file(), name
