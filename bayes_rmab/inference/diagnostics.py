"""Diagnostics as data: a `Problem` per reason not to trust a fit, and the `Verdict` built from them.

A `Problem` is the plain sentence the user reads (it *is* a ``str``, so ``print(problem)``,
``"ESS" in problem`` and comparisons with strings keep working) carrying a machine-readable ``code``
and the ``quantity`` it concerns.  The report and the CLI decide and explain from the codes, never
from the wording.  Kept free of JAX, NumPyro and ArviZ so every module can import it cheaply.
"""

from __future__ import annotations

import json
import math
from typing import Iterable, NamedTuple

__all__ = ["CODES", "Problem", "Verdict", "plain_words", "ppc_problems", "problems_from_json", "problems_to_json",
           "verdict"]

# code -> what it means for someone who will act on the numbers
CODES = {
    "rhat": "Independent runs of the sampler ended in different places, so they have not found the answer yet.",
    "one_chain": "Only one run of the sampler was made, so there is no way to check that it found the answer.",
    "ess_bulk": "Too few effectively independent draws: the credible intervals are themselves uncertain.",
    "ess_tail": "Too few effectively independent draws in the tails: the ends of the credible intervals are "
                "themselves uncertain.",
    "divergences": "The sampler had trouble exploring some values, so parts of the picture may be missing.",
    "nonfinite_loss": "The computation broke down numerically; the numbers are not meaningful.",
    "map_unconverged": "The optimisation had not settled when it stopped; the numbers may still change with more "
                       "steps.",
    "vi_unconverged": "The approximation had not settled when it stopped; the numbers may still change with more "
                      "steps.",
    "vi_khat": "The quick approximation (VI) does not match the model closely enough for many beneficiaries, "
               "by its own check: its ranges are not to be trusted. Fit with the full sampler (NUTS) instead.",
    "maxent_unconverged": "The maximum-entropy fit had not settled when it stopped; the numbers may still change "
                          "with more steps.",
    "calls_hurt": "The fit assumed that a call never lowers a beneficiary's engagement, and the call logs say "
                  "otherwise for some group: the numbers rest on an assumption the data contradict.",
    "ppc_failed": "The learned values do not reproduce the experts' choices: more of the checked numbers fall "
                  "outside the predicted range than chance explains.",
}
UNSPECIFIED = "unspecified"  # a problem saved without a code (files written before codes existed)


class Problem(str):
    """One reason not to trust a fit: the plain ``message`` (the string itself), a ``code`` (a key of
    `CODES`) and the ``quantity`` it concerns (e.g. ``"group_spread[high]"``, ``"loss"``; None when
    it concerns the fit as a whole).

    A ``str`` subclass rather than a NamedTuple so that ``result.problems`` reads, prints and
    compares as the list of sentences it always was.
    """

    code: str
    quantity: str | None

    def __new__(cls, code: str, message: str, quantity: str | None = None):
        self = super().__new__(cls, message)
        self.code, self.quantity = str(code), None if quantity is None else str(quantity)
        return self

    @property
    def message(self) -> str:
        return str.__str__(self)

    def __getnewargs__(self):  # pickling and copying keep the code
        return self.code, self.message, self.quantity

    def __repr__(self) -> str:
        return f"Problem(code={self.code!r}, message={self.message!r}, quantity={self.quantity!r})"

    def with_message(self, message: str) -> "Problem":
        """The same code and quantity with another sentence (e.g. prefixed with an imputation)."""
        return Problem(self.code, message, self.quantity)


def as_problem(problem) -> Problem:
    """A `Problem` as it is; a bare string as an `UNSPECIFIED` one."""
    return problem if isinstance(problem, Problem) else Problem(UNSPECIFIED, str(problem))


def problems_to_json(problems: Iterable) -> tuple[str, str]:
    """The two posterior attrs: ``bayes_rmab_problems`` (the sentences, as before) and
    ``bayes_rmab_problem_codes`` (``[{"code", "quantity"}, ...]``, in the same order)."""
    problems = [as_problem(p) for p in problems]
    return (json.dumps([p.message for p in problems]),
            json.dumps([{"code": p.code, "quantity": p.quantity} for p in problems]))


def problems_from_json(messages: str, codes: str | None) -> list[Problem]:
    """Inverse of `problems_to_json`.  Without codes, or codes that no longer match the sentences
    (someone edited one attr and not the other), every problem is `UNSPECIFIED`: still a problem."""
    messages = json.loads(messages)
    tags = json.loads(codes) if codes else None
    if tags is None or len(tags) != len(messages):
        tags = [{"code": UNSPECIFIED, "quantity": None}] * len(messages)
    return [Problem(tag["code"], message, tag.get("quantity")) for message, tag in zip(messages, tags)]


def plain_words(problem) -> str:
    """What a problem means, in words for the programme team, chosen by its code."""
    return CODES.get(as_problem(problem).code, "The fit reported a problem (see the technical note).")


class Verdict(NamedTuple):
    """Whether the numbers can be relied on, and why not."""

    trusted: bool
    problems: tuple  # the `Problem`s behind a "not yet", fit and model check together

    @property
    def label(self) -> str:
        """``"trusted"`` or ``"not yet"`` (the report's CSV column)."""
        return "trusted" if self.trusted else "not yet"

    @property
    def codes(self) -> tuple[str, ...]:
        """The distinct reason codes, in order of first appearance."""
        return tuple(dict.fromkeys(p.code for p in self.problems))


def verdict(problems: Iterable, ppc=None) -> Verdict:
    """The verdict on a fit: "trusted" only when its diagnostics and (when given) its posterior
    predictive check (`ppc_problems`) found nothing."""
    found = [as_problem(p) for p in problems]
    if ppc is not None:
        found += ppc_problems(ppc)
    return Verdict(not found, tuple(found))


# The check compares many numbers; about 1 in 20 lies outside its two-sided 95% range by chance, so
# a handful of flagged rows is expected from a good model.  The check fails when more rows are
# flagged than a Binomial(rows, level) count reaches with probability _PPC_ALPHA (rows are treated
# as independent, which they are not quite: the pooled rows repeat the groups').
_PPC_ALPHA = 0.01


def ppc_problems(ppc, level: float = 0.05) -> list[Problem]:
    """A ``"ppc_failed"`` problem when a `~bayes_rmab.inference.ppc.PPCResult` flags (``ppc.flagged(level)``)
    more of its counted numbers (``ppc.counted``) than chance explains, naming them; empty otherwise."""
    counted = ppc.counted
    flagged = ppc.flagged(level)
    flagged = flagged[counted[ppc.table.index.get_indexer(flagged.index)]]
    checked = int((ppc.table["observed"].notna().to_numpy() & counted).sum())
    count = len(flagged)
    if count == 0 or _binomial_tail(checked, level, count) >= _PPC_ALPHA:
        return []
    rows = [_row_words(row) for _, row in flagged.iterrows()]
    listed = "; ".join(rows[:8]) + ("; ..." if len(rows) > 8 else "")
    expected = level * checked
    message = (
        f"posterior predictive check failed: {count} of {checked} checked numbers lie outside the model's "
        f"predicted {100 * (1 - level):.0f}% range (about {expected:.1f} would by chance): {listed}"
    )
    quantity = ", ".join(dict.fromkeys(str(row["check"]) for _, row in flagged.iterrows()))
    return [Problem("ppc_failed", message, quantity)]


def _binomial_tail(n: int, p: float, k: int) -> float:
    """P(Binomial(n, p) >= k)."""
    return float(sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k, n + 1)))


def _row_words(row) -> str:
    where = ", ".join(str(row[k]) for k in ("group", "state") if k in row and _present(row[k]))
    if "time" in row and _present(row["time"]):
        where += f", week {int(row['time']) + 1}"
    return (f"{row['check']} ({where}): observed {float(row['observed']):.3g}, predicted "
            f"{float(row['low']):.3g} to {float(row['high']):.3g}")


def _present(value) -> bool:
    import pandas as pd  # only when a check is worded

    return not pd.isna(value)
