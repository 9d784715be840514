"""The ``bayes-rmab`` command line: from call logs to credible intervals and next week's call list.

Every subcommand is a thin layer over the library: ``demo`` (the whole path on the built-in cohort),
``simulate``, ``ingest``, ``fit``, ``summary``, ``report`` and ``plan``.  `main` returns the exit
code (`EXIT_OK`, `EXIT_BAD_INPUT`, `EXIT_UNTRUSTED`, `EXIT_ERROR`, `EXIT_INTERRUPTED`).  Arguments
are parsed and the input and output files checked (`_preflight`) before any heavy module is imported:
JAX, NumPyro and ArviZ come inside the commands, after ``--chains`` has set the number of CPU devices,
so ``--help`` and a mistyped path answer at once and a fit never fails at its end for its output.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import sys
import threading
import time
import traceback
import warnings
from pathlib import Path

from bayes_rmab.inference import methods  # settings objects only: no JAX

EXIT_OK = 0
EXIT_ERROR = 1  # unexpected error (a bug): please report it
EXIT_BAD_INPUT = 2  # bad input or usage, missing file, output exists without --force
EXIT_UNTRUSTED = 3  # with --strict: the fit's diagnostics say not to trust it
EXIT_INTERRUPTED = 130

_EPILOG = """\
the path, step by step:
  bayes-rmab ingest logs.csv beneficiaries.csv --out data.nc --budget 10 --state-names non-adherent,adherent
  bayes-rmab fit data.nc --out posterior.nc            (method auto: {auto_rule})
  bayes-rmab summary posterior.nc
  bayes-rmab report data.nc posterior.nc --out report.html
  bayes-rmab plan data.nc posterior.nc --out plan.csv
  bayes-rmab review-next data.nc posterior.nc --queries 30 --out review.csv   (experts fill in 'called')
  bayes-rmab add-reviews data.nc review.csv --out data2.nc                    (then fit data2.nc again)
or all of it on the built-in demo cohort:  bayes-rmab demo --out demo/

exit codes:
  0  success
  1  unexpected error (a bug; rerun with --traceback and report it)
  2  bad input or usage: unreadable or invalid file (the message names file, row and column),
     missing file, or an output that exists without --force
  3  the fit is not trustworthy by its diagnostics (only with --strict; the outputs are still written)
  130 interrupted by Ctrl-C (outputs are written atomically: no half-written file is left)

Inputs are never modified, even with --force (an output path that is an input is refused). Outputs are
written atomically and never overwritten without --force; a missing or read-only output folder is found
before any work starts.
"""

_STATE_NAMES_HELP = "comma-separated names of the states, least engaged first (e.g. 'non-adherent,adherent')"

# `fit`'s default method, in the words of `bayes_rmab.workflow.pipeline.DEFAULT_METHOD_RULE`: filled in only
# when a help is printed (`_filled`), because that module brings xarray and pandas with it
_AUTO_RULE = "{auto_rule}"
# the library's defaults that live in modules too heavy to import for --help (JAX); a test checks them
_TEMPERATURE = 0.1  # fit(temperature=...)
_IMPUTATIONS = 8  # CutTransitions(imputations=...)
_POINTWISE_MAX_ARMS = 10_000  # Storage().pointwise_max_arms


def _filled(text: str) -> str:
    if _AUTO_RULE not in text:
        return text
    from bayes_rmab.workflow.pipeline import DEFAULT_METHOD_RULE

    return text.replace(_AUTO_RULE, DEFAULT_METHOD_RULE)


class _Formatter(argparse.HelpFormatter):
    """Wraps paragraphs of the description one by one; shows defaults that say something."""

    def _fill_text(self, text, width, indent):
        text = _filled(text)
        return "\n\n".join(super(_Formatter, self)._fill_text(part, width, indent) for part in text.split("\n\n"))

    def _get_help_string(self, action):
        text = action.help or ""
        silent = action.default is None or action.default is False or action.default is argparse.SUPPRESS  # 0 is said
        if "default" not in text and not silent and action.option_strings:
            text += " (default: %(default)s)"
        return _filled(text)


class _RawFormatter(argparse.RawDescriptionHelpFormatter):
    """The main help: description and epilog as written, the default method's rule filled in."""

    def _fill_text(self, text, width, indent):
        return super()._fill_text(_filled(text), width, indent)


class _Untrusted(Exception):
    """The fit's diagnostics found problems and --strict was given."""


def _add_fitting_arguments(parser: argparse.ArgumentParser, *, auto: bool) -> None:
    """The options of a fit, for ``fit`` (``auto=True``: ``--method auto`` is the default) and ``demo``
    (NUTS).  Every method default is read from the method objects (`bayes_rmab.inference.methods`), so
    the help and the run say the library's numbers."""
    defaults = {name: settings() for name, settings in methods.METHODS.items()}  # the methods' own defaults
    names = ("auto", *methods.METHODS) if auto else tuple(methods.METHODS)
    rule = f"auto: {_AUTO_RULE}, and the run says which and why; " if auto else ""
    parser.add_argument("--model", default=None,
                        help="built-in model (monotone, hierarchical, features, unconstrained) or the path of a "
                        "model file; default: hierarchical when the data have risk groups, else monotone")
    parser.add_argument("--method", choices=names, default="auto" if auto else "nuts",
                        help=f"how to infer: {rule}map: fast best estimate, no intervals; nuts: full posterior with "
                        "credible intervals (slower); vi: fast approximate posterior")
    parser.add_argument("--temperature", type=float, default=_TEMPERATURE,
                        help="how consistently experts follow their priorities (smaller: more consistent); "
                        "fixes the scale of the rewards")
    parser.add_argument("--epochs", type=int, default=defaults["map"].max_epochs,
                        help="MAP: most optimisation steps (it stops earlier, at convergence)")
    parser.add_argument("--steps", type=int, default=defaults["vi"].num_steps, help="VI optimisation steps")
    parser.add_argument("--chains", type=int, default=defaults["nuts"].num_chains,
                        help="NUTS chains (run in parallel on CPU cores)")
    parser.add_argument("--warmup", type=int, default=defaults["nuts"].num_warmup, help="NUTS warm-up draws per chain")
    parser.add_argument("--samples", type=int, default=None,
                        help=f"posterior draws (NUTS: per chain) (default: NUTS {defaults['nuts'].num_samples}, "
                        f"VI {defaults['vi'].num_samples})")
    parser.add_argument("--transitions", choices=("hierarchical", "joint", "cut", "fixed"), default=None,
                        help="how to treat transitions estimated from call logs: hierarchical (infer them with the "
                        "rewards, each beneficiary's pooled toward their risk group's, the groups' own uncertain), "
                        "joint (infer them with the rewards, the groups' rows taken as known: empirical Bayes), "
                        "cut (a fit per draw of the transitions from the logs alone, pooled; --imputations fits), "
                        "fixed (taken as known: intervals too narrow); default: hierarchical when the dataset "
                        "records the logs (ingest, demo), else fixed")
    parser.add_argument("--calls-help", action=argparse.BooleanOptionalAction, default=None,
                        help="assume that a call never lowers the chance of becoming more engaged (hierarchical "
                        "and joint); default: assumed whenever the transitions come from call logs, and the fit "
                        "says so when the logs contradict it")
    parser.add_argument("--kind", choices=("exact_k", "bernoulli"), default=None,
                        help="how the experts' choices are modelled: exact_k (the K people named each week, "
                        "together) or bernoulli (each person on their own, the seed paper's); default: exact_k "
                        "when every week of the expert trajectories names exactly K, else bernoulli")
    parser.add_argument("--imputations", type=int, default=_IMPUTATIONS,
                        help="cut: draws of the transitions, one fit each")
    parser.add_argument("--pointwise", action="store_true",
                        help="keep the pointwise log-likelihood and the posterior predictive actions in the posterior "
                        "file at any cohort size (for az.loo and az.plot_ppc); without it they are kept up to "
                        f"{_POINTWISE_MAX_ARMS:,} beneficiaries, and the file says what it left out")
    parser.add_argument("--strict", action="store_true",
                        help="exit with code 3 when the fit's diagnostics say it is not trustworthy")


def build_parser() -> argparse.ArgumentParser:
    from bayes_rmab import __version__

    parser = argparse.ArgumentParser(
        prog="bayes-rmab",
        description="Infer what health experts value from how they act: a posterior over per-beneficiary "
        "rewards of a restless multi-armed bandit, learned from expert trajectories (who was called when), "
        "then a report with credible intervals and next week's call list.",
        epilog=_EPILOG,
        formatter_class=_RawFormatter,
    )
    parser.add_argument("--version", action="version", version=f"bayes-rmab {__version__}")
    parser.add_argument("--traceback", action="store_true", help="show the full traceback of an unexpected error")
    parser.add_argument("--quiet", "-q", action="store_true", help="print only results and errors, no progress")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    common = argparse.ArgumentParser(add_help=False)
    # SUPPRESS: absent after the command, it leaves the value given before it (bayes-rmab -q fit ...)
    common.add_argument("--quiet", "-q", action="store_true", default=argparse.SUPPRESS,
                        help="print only results and errors, no progress")
    seeded = argparse.ArgumentParser(add_help=False)
    seeded.add_argument("--seed", type=int, default=0, help="seed of every random choice in this step")
    forced = argparse.ArgumentParser(add_help=False)
    forced.add_argument("--force", action="store_true", help="replace existing output files")
    demo = commands.add_parser(
        "demo", parents=[common, seeded, forced], formatter_class=_Formatter,
        help="run the whole path on the built-in demo cohort",
        description="Run the whole path on the built-in demo cohort (Kang et al. adherence dynamics, 100 "
        "beneficiaries in three risk groups, 26 weeks): write its call logs as CSV, ingest them, build expert "
        "trajectories by editing the weeks (experts move calls from low-risk to high-risk beneficiaries), fit "
        "(NUTS by default: credible intervals, about a minute on 2 cores; --method map for a point estimate in "
        "seconds), check the fit, write the report and next week's call list, and say where each file is.",
    )
    _add_fitting_arguments(demo, auto=False)
    demo.add_argument("--out", default="bayes-rmab-demo", help="folder for every output")
    demo.add_argument("--quick", action="store_true", help="a smaller cohort and fewer weeks: about a minute")
    demo.add_argument("--rate", type=float, default=0.5,
                      help="share of the calls to low-risk beneficiaries that the experts move to high-risk ones")
    demo.add_argument("--current-rule", choices=("planner", "weighted"), default="planner",
                      help="the programme's rule behind the logs: planner (soft Whittle under one reward for "
                      "everyone) or weighted (random calls, non-adherent 3x as likely: outside the model)")
    demo.add_argument("--call-effect", choices=("reengage", "herlihy"), default="reengage",
                      help="a call closes a fifth of the gap to adherence (reengage), or multiplies P(adherent "
                      "next week) by 1.1 as in Herlihy et al. (herlihy: helps the adherent more)")

    simulate = commands.add_parser(
        "simulate", parents=[common, seeded, forced], formatter_class=_Formatter,
        help="write a synthetic dataset (the seed paper's generator)",
        description="Simulate a synthetic problem with the seed paper's generator (random transitions where a "
        "call always helps, random increasing rewards), let an expert act by the soft Whittle policy under "
        "those rewards, and write the dataset (with the true rewards, for checking a fit) as NetCDF.",
    )
    simulate.add_argument("--out", required=True, help="dataset file to write (.nc)")
    simulate.add_argument("--arms", type=int, default=20, help="N, beneficiaries")
    simulate.add_argument("--states", type=int, default=2, help="M, engagement states")
    simulate.add_argument("--budget", type=int, default=4, help="K, calls per week")
    simulate.add_argument("--discount", type=float, default=0.95, help="gamma, weight of next week against this one")
    simulate.add_argument("--trajectories", type=int, default=3, help="J, expert trajectories")
    simulate.add_argument("--horizon", type=int, default=10, help="H, weeks per trajectory")
    simulate.add_argument("--temperature", type=float, default=0.1, help="the simulated expert's temperature")

    ingest = commands.add_parser(
        "ingest", parents=[common, seeded, forced], formatter_class=_Formatter,
        help="read call-log CSVs, estimate transitions, build expert trajectories",
        description="Read the weekly call logs (columns id, week, state, called: one row per beneficiary per "
        "week) and the beneficiary table (id, risk_group, optional numeric feature columns), check them (errors "
        "name the file, row and column), estimate each beneficiary's transitions (smoothed, pooled within risk "
        "groups), build expert trajectories, and write everything to one dataset file.\n\n"
        "Expert trajectories: --expert edit (default) edits the real weeks, moving each call from a --move-from "
        "beneficiary to an uncalled --move-to one with probability --rate; --expert ideal simulates an expert who "
        "calls by a priority per (risk group, state), given with --pattern GROUP=P0,P1,... for every group; "
        "--expert file --experts-file EXPERTS.csv reads whom the experts would have called on logged weeks.\n\n"
        "The dataset records the transition counts and their Dirichlet posterior, so that 'fit' can carry "
        "what the logs leave unknown into the credible intervals.",
    )
    ingest.add_argument("logs", help="call-log CSV")
    ingest.add_argument("beneficiaries", help="beneficiary CSV")
    ingest.add_argument("--out", required=True, help="dataset file to write (.nc)")
    ingest.add_argument("--budget", type=int, default=None,
                        help="K, calls per week; a week of the logs with more calls is an error "
                        "(default: the most calls in any logged week)")
    ingest.add_argument("--discount", type=float, default=0.95, help="gamma, weight of next week against this one")
    ingest.add_argument("--states", type=int, default=2, help="M, number of engagement states (0..M-1)")
    ingest.add_argument("--state-names", default=None, help=_STATE_NAMES_HELP)
    ingest.add_argument("--prior-strength", type=_prior_strength, default="estimate",
                        help="pseudo-observations pulling a beneficiary's transitions toward their group's, or "
                        "'estimate' (default): learnt from how much the beneficiaries' logs differ")
    ingest.add_argument("--expert", choices=("edit", "ideal", "file"), default="edit",
                        help="how expert trajectories are made; file: read from --experts-file")
    ingest.add_argument("--experts-file", default=None, metavar="EXPERTS.csv",
                        help="file: the experts' decisions on logged weeks, columns id, week, called and optionally "
                        "trajectory; one row per beneficiary per week (the states come from the logs). A partial "
                        "review adds a column reviewed (1, or 0 with called left empty); beneficiaries without a row "
                        "in a reviewed week are then unreviewed, never 'not called'")
    ingest.add_argument("--move-from", default="low", help="edit: risk group whose calls are moved")
    ingest.add_argument("--move-to", default="high", help="edit: risk group that receives them")
    ingest.add_argument("--rate", type=float, default=0.5, help="edit: probability that each such call is moved")
    ingest.add_argument("--prefer-state", type=int, default=0,
                        help="edit: receivers in this state first (-1: no preference)")
    ingest.add_argument("--segment-weeks", type=int, default=None,
                        help="edit: cut the weeks into trajectories of this many weeks (default: one trajectory)")
    ingest.add_argument("--pattern", action="append", default=[], metavar="GROUP=P0,P1,...",
                        help="ideal: call priorities of a risk group per state (repeat for every group)")
    ingest.add_argument("--weeks", type=int, default=None, help="ideal: weeks per trajectory (default: as logged)")
    ingest.add_argument("--trajectories", type=int, default=3, help="ideal: number of trajectories")

    fit = commands.add_parser(
        "fit", parents=[common, seeded, forced], formatter_class=_Formatter,
        help="infer the rewards from a dataset's expert trajectories",
        description="Infer the rewards the experts act on from the dataset's trajectories and write the posterior "
        "(an ArviZ InferenceData NetCDF file). The method, by default (--method auto): " + _AUTO_RULE + ". "
        "NUTS gives credible intervals and convergence diagnostics; VI a fast approximate posterior (its "
        "intervals can be too narrow); --method map a best estimate only, in seconds. The diagnostics are "
        "printed; with --strict an untrustworthy fit exits with code 3 (the file is still written).",
    )
    _add_fitting_arguments(fit, auto=True)
    fit.add_argument("dataset", help="dataset file (.nc) from ingest or simulate")
    fit.add_argument("--out", required=True, help="posterior file to write (.nc)")

    summary = commands.add_parser(
        "summary", parents=[common], formatter_class=_Formatter,
        help="print a fit's summary and diagnostics",
        description="Print the ArviZ summary table of a posterior file's identified reward differences (each "
        "state's reward above the least engaged state's; one row per beneficiary and state) and of any parameter "
        "the diagnostics flagged, then the fit's settings and its verdict in words: last, so that they stay on "
        "the screen.",
    )
    summary.add_argument("posterior", help="posterior file (.nc) from fit")
    summary.add_argument("--strict", action="store_true", help="exit with code 3 when the diagnostics found problems")

    report = commands.add_parser(
        "report", parents=[common, seeded, forced], formatter_class=_Formatter,
        help="write the HTML report (and its CSV) for health partners",
        description="Write one self-contained HTML file for the programme team (what the experts seem to value, "
        "per risk group and beneficiary with 90% credible intervals, a forest plot, whether the fit can be trusted, "
        "a posterior predictive check, and how next week's calls would change compared with the current rule) and "
        "a CSV of its numbers beside it (same name, .csv).",
    )
    report.add_argument("dataset", help="dataset file (.nc)")
    report.add_argument("posterior", help="posterior file (.nc) fitted on that dataset")
    report.add_argument("--out", required=True, help="HTML file to write; the CSV gets the same name with .csv")
    report.add_argument("--draws", type=int, default=200, help="posterior predictive simulations")

    plan = commands.add_parser(
        "plan", parents=[common, seeded, forced], formatter_class=_Formatter,
        help="write next week's call list",
        description="Plan next week's calls from the posterior: for every posterior draw, the K beneficiaries "
        "whose call is worth most in their current state (the last observed week of the dataset); the list "
        "calls the K most often chosen. The CSV has each beneficiary's chance of being among the K and the "
        "90% interval of their priority (Whittle index).",
    )
    plan.add_argument("dataset", help="dataset file (.nc)")
    plan.add_argument("posterior", help="posterior file (.nc) fitted on that dataset")
    plan.add_argument("--out", required=True, help="CSV file to write")
    plan.add_argument("--budget", type=int, default=None, help="calls to plan (default: the dataset's K)")

    review = commands.add_parser(
        "review-next", parents=[common, seeded, forced], formatter_class=_Formatter,
        help="write a form of the decisions the experts should review next",
        description="Choose the decisions (beneficiary, logged week, at the logged states) whose answers would "
        "teach the posterior most, and write them as a form for the experts: id, risk group, week, state, an "
        "empty 'called' column to fill in with 1 or 0, and why each was chosen. Read the answers back with "
        "'bayes-rmab add-reviews', then fit again. --objective information (default) asks where the plausible "
        "reward settings disagree most (mutual information); decision asks what would change next week's call "
        "list most; uncertainty asks where the fit is least sure; group_sd asks what would narrow the risk groups' "
        "values most (their posterior standard deviations); random is the baseline. Needs a posterior "
        "with draws (NUTS or VI).",
    )
    review.add_argument("dataset", help="dataset file (.nc)")
    review.add_argument("posterior", help="posterior file (.nc) fitted on that dataset")
    review.add_argument("--queries", type=int, default=30, help="questions on the form")
    review.add_argument("--out", required=True, help="CSV form to write")
    review.add_argument("--objective", choices=("information", "decision", "uncertainty", "random", "group_sd"),
                        default="information", help="what a question is worth")
    review.add_argument("--draws", type=int, default=1000, help="posterior draws used, at most")

    add_reviews = commands.add_parser(
        "add-reviews", parents=[common, forced], formatter_class=_Formatter,
        help="add the experts' answers on a review form to a dataset",
        description="Read a review form from 'bayes-rmab review-next' with the experts' answers in its 'called' "
        "column (1 called, 0 not called; empty: not answered, which stays unknown, never 'not called') and "
        "write a new dataset with the answers added, for the next fit.",
    )
    add_reviews.add_argument("dataset", help="dataset file (.nc) the form was made from")
    add_reviews.add_argument("reviews", help="the filled-in review form (CSV)")
    add_reviews.add_argument("--out", required=True, help="dataset file to write (.nc)")
    return parser


# ---------------------------------------------------------------------------------------------------
# entry point


def main(argv: list[str] | None = None, *, exit_on_interrupt: bool | None = None) -> int:
    """Run ``bayes-rmab`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code.

    ``exit_on_interrupt`` (default: when ``argv`` is None, i.e. run as the program) makes Ctrl-C end the
    process at once with exit code 130 (`_exit_on_interrupt`); otherwise it is a KeyboardInterrupt,
    reported and returned as 130.
    """
    if argv is None if exit_on_interrupt is None else exit_on_interrupt:
        _exit_on_interrupt()
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse: --help / --version (0) or usage errors (2)
        return int(exit_.code or 0) if not isinstance(exit_.code, str) else EXIT_BAD_INPUT
    if args.command is None:
        parser.print_help()
        return EXIT_OK
    try:
        _preflight(args)
        if getattr(args, "method", None) == "nuts" and getattr(args, "chains", 1) > 1:
            _set_cpu_devices(args.chains)
        from bayes_rmab.inference.heartbeat import heartbeats

        with heartbeats(not getattr(args, "quiet", False)):  # off a terminal, a line a minute in long stages
            return _COMMANDS[args.command](args)
    except _Untrusted as untrusted:
        print(f"bayes-rmab: {untrusted}", file=sys.stderr)
        return EXIT_UNTRUSTED
    # InputError is a ValueError
    except (ValueError, FileExistsError, FileNotFoundError, IsADirectoryError, NotADirectoryError,
            PermissionError) as error:
        print(f"bayes-rmab {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("bayes-rmab: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as error:  # noqa: BLE001: the last line of defence, reported as a bug
        if _out_of_memory(error):  # a limit met (e.g. RLIMIT_AS): said as such, not as a bug
            print(f"bayes-rmab {args.command}: error: out of memory: {_one_line(error)}; {_memory_words(args.command)}",
                  file=sys.stderr)
            return EXIT_ERROR
        if args.traceback:
            traceback.print_exc()
        print(
            f"bayes-rmab {args.command}: unexpected error ({type(error).__name__}): {_one_line(error)}"
            + ("" if args.traceback else "  [rerun with --traceback for details]"),
            file=sys.stderr,
        )
        return EXIT_ERROR


def _exit_on_interrupt() -> None:
    """Ctrl-C, from now on: the temporaries of unfinished writes removed, "bayes-rmab: interrupted", exit 130.

    Not by KeyboardInterrupt, which Python raises only between bytecodes of the main thread: it waits for
    a long XLA call to return, it is swallowed when it lands in JAX's garbage-collection callback
    ("Exception ignored in: _xla_gc_callback", and the fit runs on), and raised in the middle of a
    computation it leaves XLA's threads running while the interpreter tears down the objects they use: a
    segmentation fault at exit (7 of 8 tries in issue 13).  Instead SIGINT is blocked in every thread
    (threads inherit the mask, so this runs before JAX starts any), one thread waits for it, and
    ``os._exit`` skips the teardown.  Outputs are written atomically, so no output is left half-written.
    """
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        return  # Windows, or main() called from a thread: KeyboardInterrupt as usual
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return  # started in the background by a shell that ignores Ctrl-C for it: keep ignoring it
    from bayes_rmab.core.files import remove_temporaries  # imported here, not in the thread: no import lock there

    def wait_for_interrupt():
        signal.sigwait({signal.SIGINT})
        remove_temporaries()
        # os.write, not print: sys.stderr's lock may be held by the main thread, stopped mid-line
        os.write(2, ("\n" if os.isatty(2) else "").encode() + b"bayes-rmab: interrupted\n")
        os._exit(EXIT_INTERRUPTED)

    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    threading.Thread(target=wait_for_interrupt, name="bayes-rmab-interrupt", daemon=True).start()


def _set_cpu_devices(count: int) -> None:
    """As many CPU devices as chains, so NUTS runs them in parallel; must precede JAX's first computation."""
    import numpyro

    numpyro.set_host_device_count(int(count))
    try:
        import jax

        jax.config.update("jax_num_cpu_devices", int(count))
    except Exception:  # noqa: BLE001: an older JAX, or a backend already running (then chains vectorise)
        pass


def _out_of_memory(error: BaseException) -> bool:
    """Whether ``error`` is an allocation that failed: Python's MemoryError, XLA's RESOURCE_EXHAUSTED
    (raised, not killed, where the process's address space is limited), or a compiled module that
    could not be mapped into memory by a lazy import (the same limit met: issue 23's ingest at 10^6)."""
    text = str(error)
    return (isinstance(error, MemoryError) or text.startswith("RESOURCE_EXHAUSTED")
            or (isinstance(error, ImportError) and "failed to map segment" in text))


def _memory_words(command: str) -> str:
    """What memory there is now, in words, for an out-of-memory error of ``command``."""
    from bayes_rmab.inference import memory

    available, where = memory.available_memory()
    if available is None:
        return "the memory this process may use could not be read"
    advice = "; fewer stored draws (--samples) or --method map need less" if command == "fit" else ""
    return f"{available / 2**30:.2f} GiB {where} now{advice}"


def _one_line(error: BaseException) -> str:
    text = str(error) or type(error).__name__
    if isinstance(error, FileNotFoundError) and error.filename and str(error.filename) not in text:
        text = f"{text}: {error.filename}"
    return " ".join(text.split())


class _Progress:
    """Step messages on stderr, with the time each took."""

    def __init__(self, quiet: bool, total: int | None = None):
        self.quiet, self.total, self.count, self.started = quiet, total, 0, None

    def step(self, message: str) -> None:
        self.done()
        self.count += 1
        prefix = f"[{self.count}/{self.total}] " if self.total else ""
        if not self.quiet:
            print(f"{prefix}{message} ...", file=sys.stderr, flush=True)
        self.started = time.perf_counter()

    def done(self) -> None:
        if self.started is not None and not self.quiet:
            print(f"    done in {time.perf_counter() - self.started:.1f} s", file=sys.stderr, flush=True)
        self.started = None


def _say(args, message: str) -> None:
    print(message, flush=True)


def _refuse_existing(*paths, force: bool, inputs=()) -> None:
    """Refuse outputs that exist (without --force), that are an input (even with --force), or that cannot be
    written (a missing or read-only folder): checked before any work, so a long fit cannot fail at its end."""
    for path in map(Path, paths):
        for source in map(Path, inputs):
            if _same_file(path, source):
                raise ValueError(
                    f"the output {str(path)!r} is also an input; inputs are never modified, even with --force: "
                    "write the output elsewhere"
                )
        if path.is_dir():
            raise IsADirectoryError(f"the output {str(path)!r} is a folder; give the path of a file to write")
        if path.exists() and not force:
            raise FileExistsError(f"{str(path)!r} already exists; pass --force to replace it")
        _require_writable_folder(path.parent, path)


def _same_file(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        return a.samefile(b)  # also through links and different spellings of one path
    return a.resolve() == b.resolve()


def _require_writable_folder(folder: Path, path: Path) -> None:
    if not folder.is_dir():
        raise FileNotFoundError(f"the folder {str(folder)!r} does not exist; create it first to write {str(path)!r}")
    # a probe file rather than os.access: it also catches read-only mounts, and ACLs that access() misreads
    probe = folder / f".bayes-rmab-probe-{os.getpid()}.tmp"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except FileExistsError:
        pass
    except OSError as error:
        raise PermissionError(
            f"cannot write in the folder {str(folder)!r} ({error.strerror or error}), so not {str(path)!r}"
        ) from None
    probe.unlink(missing_ok=True)


def _require_file(path, what: str) -> None:
    if not Path(path).is_file():
        raise FileNotFoundError(f"no {what} file at {str(path)!r}")


def _load_posterior(path):
    """`load_fit`, with a message naming the file and what it holds when it is not a posterior."""
    from bayes_rmab.core.files import describe_file
    from bayes_rmab.inference.fitting import load_fit

    _require_file(path, "posterior")
    try:
        return load_fit(path)
    except PermissionError:
        raise
    except Exception as error:  # noqa: BLE001: whatever breaks in reading, the file is the likeliest cause
        kind, words = describe_file(path)
        if kind == "posterior":
            reason = f"it looks like a bayes-rmab posterior, but reading it failed ({_one_line(error)})"
        else:
            reason = f"it is {words}"
        raise ValueError(f"{str(path)!r} is not a posterior written by 'bayes-rmab fit': {reason}") from error


_INPUTS = {"logs": "call-log", "beneficiaries": "beneficiary", "experts_file": "experts' decisions",
           "dataset": "dataset", "posterior": "posterior", "reviews": "review form"}
_DEMO_OUTPUTS = ("logs.csv", "beneficiaries.csv", "dataset.nc", "posterior.nc", "report.html", "report.csv", "plan.csv")


# integer flags that must be positive, whichever command has them
_POSITIVE = ("budget", "epochs", "steps", "chains", "warmup", "samples", "draws", "arms", "states", "trajectories",
             "horizon", "weeks", "segment_weeks", "imputations", "queries")


def _preflight(args) -> None:
    """Check the input files and the outputs before any heavy import or work: a mistake costs seconds, not a fit."""
    inputs = []
    for name, what in _INPUTS.items():
        path = getattr(args, name, None)
        if path is not None:
            _require_file(path, what)
            inputs.append(path)
    if args.command == "demo":
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise FileExistsError(f"{str(out)!r} exists and is not a folder")
        if out.is_dir():
            _refuse_existing(*(out / name for name in _DEMO_OUTPUTS), force=args.force)
        else:  # the command creates it: the nearest existing folder above must take it
            existing = next(parent for parent in out.absolute().parents if parent.is_dir())
            _require_writable_folder(existing, out)
    elif args.command == "report":
        out = Path(args.out)
        if out.suffix.lower() == ".csv":
            raise ValueError(f"--out {str(out)!r}: give the HTML file (report.html); its CSV is written beside it")
        _refuse_existing(out, out.with_suffix(".csv"), force=args.force, inputs=inputs)
    elif getattr(args, "out", None) is not None:
        _refuse_existing(args.out, force=args.force, inputs=inputs)
    for name in _POSITIVE:
        if getattr(args, name, None) is not None and getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be a positive integer; got {getattr(args, name)}")
    if args.command == "ingest":
        if args.states < 2:
            raise ValueError(f"--states must be at least 2 (the engagement states 0..M-1); got {args.states}")
        _state_names(args.state_names, args.states)
        _patterns(args.pattern)
    if args.command == "simulate" and args.budget > args.arms:
        raise ValueError(f"--budget {args.budget} is more than the {_count(args.arms, 'arm')} (--arms): "
                         "K calls a week need at least K beneficiaries")


def _count(n: int, singular: str, plural: str | None = None) -> str:
    """``"1 beneficiary"``, ``"2 beneficiaries"``: the noun agrees with the number."""
    if n == 1:
        return f"{n} {singular}"
    if plural is None:
        plural = singular[:-1] + "ies" if singular.endswith("y") and singular[-2:-1] not in "aeiou" else singular + "s"
    return f"{n} {plural}"


# ---------------------------------------------------------------------------------------------------
# steps shared by the commands


def _state_names(text, n_states):
    if text is None:
        return None
    names = [name.strip() for name in text.split(",")]
    if len(names) != n_states or not all(names):
        raise ValueError(f"--state-names needs {n_states} non-empty comma-separated names; got {text!r}")
    return names


def _patterns(items):
    patterns = {}
    for item in items:
        group, sep, values = item.partition("=")
        if not sep or not group.strip():
            raise ValueError(f"--pattern must look like GROUP=P0,P1,...; got {item!r}")
        try:
            patterns[group.strip()] = [float(v) for v in values.split(",")]
        except ValueError:
            raise ValueError(f"--pattern {item!r}: the priorities must be numbers") from None
    return patterns


# the expert builders' parameters, as the flags that set them
_FLAGS = {"move_from": "--move-from", "move_to": "--move-to", "rate": "--rate", "prefer_state": "--prefer-state",
          "segment_weeks": "--segment-weeks", "patterns": "--pattern"}


@contextlib.contextmanager
def _in_flag_words():
    """A ValueError of the library, reworded with the flags: "move_from='x'" reads "--move-from 'x'"."""
    try:
        yield
    except ValueError as error:
        text = re.sub(r"\bpatterns\[('[^']*')\]", r"--pattern \1", str(error))
        text = re.sub(r"\b(" + "|".join(_FLAGS) + r")\b(=?)", lambda m: _FLAGS[m[1]] + (" " if m[2] else ""), text)
        raise ValueError(text) from error


def _prior_strength(text: str):
    """``--prior-strength``: a positive number or ``estimate``."""
    if text == "estimate":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number or 'estimate'; got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number or 'estimate'; got {text!r}")
    return value


def _experts(args):
    """How ``ingest`` builds the expert trajectories, from its flags."""
    from bayes_rmab.workflow.pipeline import DecisionsFile, EditWeeks, IdealPatterns

    if args.expert == "file":
        if not args.experts_file:
            raise ValueError("--expert file needs --experts-file EXPERTS.csv")
        return DecisionsFile(args.experts_file)
    if args.expert == "edit":
        return EditWeeks(args.move_from, args.move_to, args.rate, None if args.prefer_state < 0 else args.prefer_state,
                         args.segment_weeks)
    patterns = _patterns(args.pattern)
    if not patterns:
        raise ValueError("--expert ideal needs --pattern GROUP=P0,P1,... for every risk group")
    return IdealPatterns(patterns, args.weeks, args.trajectories)


def _build_dataset(args, logs, experts, *, budget, state_names, discount, progress, attrs=None):
    from bayes_rmab.workflow.pipeline import build_dataset

    with _in_flag_words():
        return build_dataset(
            logs, experts, budget=budget, discount=discount, state_names=state_names,
            prior_strength=getattr(args, "prior_strength", "estimate"), seed=args.seed, attrs=attrs,
            progress=progress.step,
        )


def _fit(args, dataset, progress):
    from bayes_rmab.inference.fitting import fit
    from bayes_rmab.inference.storage import Storage
    from bayes_rmab.inference.uncertain_transitions import CutTransitions
    from bayes_rmab.workflow.pipeline import default_model

    model = args.model or default_model(dataset)
    if model == "hierarchical" and dataset.risk_groups is None:
        raise ValueError("the hierarchical model needs risk groups, and this dataset has none; use --model monotone")
    method = _method(args)
    detail = _method_words(method)
    transitions = args.transitions
    if transitions is None:
        transitions = "hierarchical" if dataset.transition_counts is not None else "fixed"
    if transitions == "cut":
        transitions = CutTransitions(imputations=args.imputations)
        detail += f", {_count(args.imputations, 'imputation')} of the transitions"
    else:
        helps = transitions in ("hierarchical", "joint") if args.calls_help is None else args.calls_help
        detail += f", transitions {transitions}" + (", calls help" if helps else "")
    exactly_k = dataset.trajectories.pulls_exactly(dataset.problem.budget)
    kind = args.kind or ("exact_k" if exactly_k else "bernoulli")
    detail += ", the experts' K a week as a set" if kind == "exact_k" else ", each call on its own"
    progress.step(f"fitting model {model!r} ({detail}; the first run compiles, which takes a while)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the problems are reported below, in words
        result = fit(
            dataset, model=model, method=method, temperature=args.temperature, seed=args.seed,
            progress_bar=False if args.quiet else None, transition_mode=transitions,
            kind=args.kind, calls_help=args.calls_help, storage=Storage(pointwise=True) if args.pointwise else None,
        )
    progress.done()
    return result


def _fit_lines(result) -> list[str]:
    """The fit's one-line description, then what its file thinned or left out (`FitResult.storage_notes`)."""
    return [str(result).splitlines()[0], *(f"  stored: {note}" for note in result.storage_notes)]


def _method(args):
    """The settings object of ``args.method`` (``auto`` resolved before) with its flags applied; the flags'
    defaults are the object's own (`_add_fitting_arguments`), and ``--samples`` left out keeps them."""
    settings = {
        "map": dict(max_epochs=args.epochs),
        "vi": dict(num_steps=args.steps, num_samples=args.samples),
        "nuts": dict(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples),
    }[args.method]
    return methods.METHODS[args.method](**{name: value for name, value in settings.items() if value is not None})


def _method_words(method) -> str:
    if method.name == "map":
        return f"MAP, L-BFGS to convergence, at most {_count(method.max_epochs, 'step')}"
    if method.name == "vi":
        return f"VI, {_count(method.num_steps, 'step')}"
    return f"NUTS, {_count(method.num_chains, 'chain')} x ({method.num_warmup} warm-up + {method.num_samples} draws)"


def _resolve_method(args, dataset) -> None:
    """``--method auto``: the library's rule (`bayes_rmab.workflow.pipeline.default_method`), said in one line;
    with NUTS, one CPU device per chain, as an explicit ``--method nuts`` gets in `main`."""
    if args.method != "auto":
        return
    from bayes_rmab.workflow.pipeline import default_method

    args.method, reason = default_method(dataset)
    _say(args, f"method: {args.method.upper()} ({reason})")
    if args.method == "nuts" and args.chains > 1:
        _set_cpu_devices(args.chains)  # JAX has not computed anything yet: only the dataset was read


def _diagnostics_lines(result, ppc=None) -> list[str]:
    """The verdict (`bayes_rmab.inference.diagnostics.verdict`: diagnostics, and the model check when run), with
    each problem's code, what it concerns and its sentence."""
    decided = _verdict(result, ppc)
    if not decided.trusted:
        return [f"verdict: not yet -- the fit is NOT trustworthy as it stands "
                f"({_count(len(decided.problems), 'problem')}: {', '.join(decided.codes)}):"] + [
            f"  - [{problem.code}" + (f", {problem.quantity}" if problem.quantity else "") + f"] {problem}"
            for problem in decided.problems
        ]
    checked = "diagnostics: no problems found" + ("" if ppc is None else "; the posterior predictive check passed")
    if result.method == "map":
        return [f"verdict: trusted -- {checked} (a MAP point estimate: no credible intervals; use --method nuts)"]
    return [f"verdict: trusted -- {checked}"]


def _verdict(result, ppc=None):
    from bayes_rmab.inference.diagnostics import verdict

    return verdict(result.problems, ppc)


def _write_report(args, dataset, result, out, progress, *, draws, force):
    from bayes_rmab.workflow.pipeline import write_outputs

    outputs = write_outputs(dataset, result, out, draws=draws, seed=args.seed, overwrite=force, progress=progress.step)
    progress.done()
    return outputs


def _group_counts(plan) -> str:
    called = plan.table[plan.table["call"].astype(bool)]
    counts = called["risk_group"].astype(str).value_counts()
    return ", ".join(f"{group}: {count}" for group, count in counts.items())


# ---------------------------------------------------------------------------------------------------
# commands


def _command_demo(args) -> int:
    from bayes_rmab.workflow.cohort import demo_cohort, write_demo_csvs
    from bayes_rmab.core.data import save_dataset
    from bayes_rmab.workflow.ingest import read_logs
    from bayes_rmab.workflow.pipeline import EditWeeks

    out = Path(args.out)  # checked by _preflight
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    progress = _Progress(args.quiet, total=9)
    sizes, weeks = ((10, 14, 10), 12) if args.quick else ((30, 40, 30), 26)
    progress.step(f"writing the demo cohort's call logs ({sum(sizes)} beneficiaries, {weeks} weeks)")
    cohort = demo_cohort(args.seed, n_per_group=sizes, weeks=weeks, current_rule=args.current_rule,
                         call_effect=args.call_effect)
    logs_path, beneficiaries_path = write_demo_csvs(out, cohort, args.seed + 1, overwrite=args.force)
    progress.step("reading and checking the CSV files")
    logs = read_logs(logs_path, beneficiaries_path, budget=cohort.problem.budget)
    experts = EditWeeks(move_from="low", move_to="high", rate=args.rate, prefer_state=0)
    dataset = _build_dataset(
        args, logs, experts, budget=cohort.problem.budget, state_names=list(cohort.state_names),
        discount=cohort.problem.discount, progress=progress, attrs=dict(cohort.attrs),
    )
    dataset_path = save_dataset(dataset, out / "dataset.nc", overwrite=args.force)
    if args.quick and args.method == "nuts":
        args.warmup, args.samples = min(args.warmup, 200), min(args.samples or 200, 200)
    result = _fit(args, dataset, progress)
    posterior_path = result.save(out / "posterior.nc", overwrite=args.force)
    outputs = _write_report(
        args, dataset, result, out / "report.html", progress, draws=100 if args.quick else 200, force=args.force
    )
    html_path, csv_path, ppc, plan = outputs
    plan_path = plan.to_csv(out / "plan.csv", overwrite=args.force)
    progress.done()
    moved = dataset.attrs.get("expert_calls_moved")
    lines = [
        f"bayes-rmab demo: done in {time.perf_counter() - started:.0f} s",
        f"  call logs (CSV, one row per beneficiary per week): {logs_path}",
        f"  beneficiary table (CSV):                           {beneficiaries_path}",
        f"  dataset (transitions + expert trajectories, {_count(moved or 0, 'call')} moved low -> high): "
        f"{dataset_path}",
        f"  posterior ({result.method}, model {result.model!r}):  {posterior_path}",
        f"  report for the programme team (open in a browser):  {html_path}",
        f"  the report's numbers (CSV):                         {csv_path}",
        f"  next week's call list (CSV, {_count(int(plan.called.sum()), 'call')}: {_group_counts(plan)}): {plan_path}",
        *_diagnostics_lines(result, ppc),
    ]
    _say(args, "\n".join(lines))
    if args.strict and not _verdict(result, ppc).trusted:
        raise _Untrusted("the fit is not trustworthy (see above); exit code 3 because of --strict")
    return EXIT_OK


def _command_simulate(args) -> int:
    import jax

    from bayes_rmab.core.data import RMABDataset, save_dataset
    from bayes_rmab.core.simulate import random_rewards, random_rmab, rollout

    progress = _Progress(args.quiet)
    progress.step(f"simulating N={args.arms} arms, M={args.states} states, J={args.trajectories} x H={args.horizon}")
    keys = jax.random.split(jax.random.key(args.seed), 3)
    problem = random_rmab(keys[0], args.arms, args.states, budget=args.budget, discount=args.discount)
    truth = random_rewards(keys[1], args.arms, args.states)
    trajectories = rollout(
        keys[2], problem, truth, n_trajectories=args.trajectories, horizon=args.horizon, temperature=args.temperature
    )
    dataset = RMABDataset(
        problem, trajectories, true_rewards=truth,
        attrs=dict(source="bayes-rmab simulate (seed paper's generator)", expert_method="soft Whittle rollout",
                   expert_temperature=float(args.temperature), seed=int(args.seed)),
    )
    path = save_dataset(dataset, args.out, overwrite=args.force)
    progress.done()
    _say(args, f"wrote {path}: synthetic dataset, N={args.arms}, M={args.states}, K={args.budget}, "
               f"{_count(args.trajectories, 'trajectory')} of {_count(args.horizon, 'step')}, true rewards included")
    return EXIT_OK


def _command_ingest(args) -> int:
    from bayes_rmab.core.data import save_dataset
    from bayes_rmab.workflow.ingest import read_logs

    state_names = _state_names(args.state_names, args.states)
    progress = _Progress(args.quiet, total=3)
    progress.step(f"reading and checking {args.logs} and {args.beneficiaries}")
    logs = read_logs(args.logs, args.beneficiaries, n_states=args.states, budget=args.budget)
    budget = args.budget or int(max(logs.calls.sum(1).max(), 1))
    dataset = _build_dataset(
        args, logs, _experts(args), budget=budget, state_names=state_names, discount=args.discount, progress=progress
    )
    path = save_dataset(dataset, args.out, overwrite=args.force)
    progress.done()
    traj = dataset.trajectories
    lines = [
        f"wrote {path}: {_count(len(logs.arm_ids), 'beneficiary')}, {_count(len(logs.weeks), 'week')} "
        f"({int(logs.weeks[0])}..{int(logs.weeks[-1])}), K={_count(budget, 'call')} a week, "
        f"{_count(traj.n_trajectories, 'expert trajectory', 'expert trajectories')} of {_count(traj.horizon, 'week')} "
        f"({dataset.attrs['expert_method']})",
    ]
    if "expert_calls_moved" in dataset.attrs:
        lines.append(f"  experts' edit: {dataset.attrs['expert_calls_moved']} of "
                     f"{_count(dataset.attrs['expert_calls_eligible'], 'call')} to {args.move_from!r} "
                     f"moved to {args.move_to!r} "
                     f"({dataset.attrs['expert_calls_blocked']} could not be moved)")
    if traj.observed is not None:
        lines.append(f"  partial review: {int(traj.observed.sum())} of {traj.observed.size} decisions reviewed "
                     f"({_count(int(traj.fully_observed_steps.sum()), 'week')} in full); the others are unknown, not 'not called'")
    if "transitions_notes" in dataset.attrs:
        lines.append(f"  note: {dataset.attrs['transitions_notes']}")
    if logs.ignored_columns:
        lines.append(f"  ignored columns: {', '.join(logs.ignored_columns)}")
    _say(args, "\n".join(lines))
    return EXIT_OK


def _command_fit(args) -> int:
    from bayes_rmab.core.data import load_dataset

    dataset = load_dataset(args.dataset)
    _resolve_method(args, dataset)
    progress = _Progress(args.quiet)
    result = _fit(args, dataset, progress)
    path = result.save(args.out, overwrite=args.force)
    _say(args, "\n".join([f"wrote {path}", *_fit_lines(result), *_diagnostics_lines(result)]))
    if args.strict and result.problems:
        raise _Untrusted("the fit is not trustworthy (see above); exit code 3 because of --strict")
    return EXIT_OK


def _command_summary(args) -> int:
    result = _load_posterior(args.posterior)
    attrs = result.idata.posterior.attrs
    import pandas as pd

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        table = result.summary()
    settings = ", ".join(f"{k}={attrs[k]}" for k in ("temperature", "kind", "seed", "budget", "discount") if k in attrs)
    flagged = [label for label in table.index if not str(label).startswith("rewards[")]
    interval = ("" if result.method == "map" else
                "; interval: 90% equal-tailed (eti_5%, eti_95%: the 5% and 95% posterior quantiles, as in the report)")
    heading = ("reward differences (each state's reward above the least engaged state's)"
               + (", and the parameters the diagnostics flagged" if flagged else "") + interval + ":")
    with pd.option_context("display.max_rows", 200, "display.width", 120, "display.max_columns", 20):
        rows = table.to_string()
    # the table first (one row per arm: 100 on the demo) and the verdict last, where the terminal leaves it
    _say(args, "\n".join([heading, rows, "", *_fit_lines(result), f"  settings: {settings}",
                          *_diagnostics_lines(result)]))
    if args.strict and result.problems:
        raise _Untrusted("the fit is not trustworthy (see above); exit code 3 because of --strict")
    return EXIT_OK


def _command_report(args) -> int:
    from bayes_rmab.core.data import load_dataset

    out = Path(args.out)
    dataset = load_dataset(args.dataset)
    result = _load_posterior(args.posterior)
    progress = _Progress(args.quiet, total=4)
    outputs = _write_report(args, dataset, result, out, progress, draws=args.draws, force=args.force)
    _say(args, f"wrote {outputs.html} (open in a browser) and {outputs.csv}\n"
         + "\n".join(_diagnostics_lines(result, outputs.ppc)))
    return EXIT_OK


def _command_plan(args) -> int:
    from bayes_rmab.core.data import load_dataset
    from bayes_rmab.workflow.pipeline import plan_next_week

    dataset = load_dataset(args.dataset)
    if args.budget is not None and args.budget > dataset.problem.n_arms:
        raise ValueError(f"--budget {args.budget} is more than the dataset's "
                         f"{_count(dataset.problem.n_arms, 'beneficiary')} ({args.dataset})")
    result = _load_posterior(args.posterior)
    progress = _Progress(args.quiet)
    progress.step("planning next week's calls")
    plan = plan_next_week(dataset, result, budget=args.budget, seed=args.seed)
    path = plan.to_csv(args.out, overwrite=args.force)
    progress.done()
    _say(args, f"wrote {path}: {_count(int(plan.called.sum()), 'call')} ({_group_counts(plan)})")
    return EXIT_OK


def _command_review_next(args) -> int:
    from bayes_rmab.core.data import load_dataset
    from bayes_rmab.workflow.review import next_reviews

    dataset = load_dataset(args.dataset)
    result = _load_posterior(args.posterior)
    progress = _Progress(args.quiet)
    progress.step(f"choosing {_count(args.queries, 'question')} for the experts ({args.objective})")
    form = next_reviews(dataset, result, queries=args.queries, objective=args.objective, seed=args.seed,
                        max_draws=args.draws)
    path = form.to_csv(args.out, overwrite=args.force)
    progress.done()
    bits = float(form.design.information.sum()) / 0.6931471805599453  # nats to bits
    _say(args, f"wrote {path}: {_count(args.queries, 'question')} for the experts (about {bits:.1f} bits in all, "
               "before any answer); fill in 'called' with 1 or 0, then: bayes-rmab add-reviews "
               f"{args.dataset} {path} --out NEW.nc")
    return EXIT_OK


def _command_add_reviews(args) -> int:
    from bayes_rmab.core.data import load_dataset, save_dataset
    from bayes_rmab.workflow.review import add_reviews

    dataset = load_dataset(args.dataset)
    updated, answered, blank = add_reviews(dataset, args.reviews)
    if not answered:
        raise ValueError(f"{args.reviews}: no question has an answer in 'called' ({_count(blank, 'blank row')}); "
                         "nothing to add")
    path = save_dataset(updated, args.out, overwrite=args.force)
    _say(args, f"wrote {path}: {_count(answered, 'answer')} added" + (f", {blank} left blank (unknown)" if blank else "")
         + f"; {int(updated.trajectories.observed_mask.sum())} reviewed decisions in all. Fit it again: "
         f"bayes-rmab fit {path} --out POSTERIOR.nc")
    return EXIT_OK


_COMMANDS = {
    "review-next": _command_review_next,
    "add-reviews": _command_add_reviews,
    "demo": _command_demo,
    "simulate": _command_simulate,
    "ingest": _command_ingest,
    "fit": _command_fit,
    "summary": _command_summary,
    "report": _command_report,
    "plan": _command_plan,
}


if __name__ == "__main__":
    sys.exit(main())
