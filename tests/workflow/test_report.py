"""The health-partner report: numbers apart from the page, self-contained, escaped, honest about
diagnostics, readable on a phone."""

import re
from html.parser import HTMLParser

import numpy as np
import pandas as pd
import pytest

from bayes_rmab.inference._arviz import az
from bayes_rmab.workflow.cohort import demo_cohort, simulate_current_rule
from bayes_rmab.core.data import RMABDataset
from bayes_rmab.inference.diagnostics import Problem
from bayes_rmab.inference.fitting import FitResult
from bayes_rmab.inference.ppc import CHECKS, COLUMNS, PPCResult
from bayes_rmab.workflow.planning import CallPlan
from bayes_rmab.core.problem import Trajectories
from bayes_rmab.workflow.report import CSV_COLUMNS, model_check, provenance, report_numbers
from bayes_rmab.workflow.report_html import write_report

EVIL = "<script>alert('x')</script>&"
SIMULATIONS = 200


@pytest.fixture(scope="module")
def dataset():
    """6 beneficiaries (2 per group), one hostile id and group name; 6 weeks of the current rule."""
    cohort = demo_cohort(0, n_per_group=(2, 2, 2), budget=2, weeks=6, current_rule="weighted")
    states, calls = simulate_current_rule(cohort, 1)
    ids = cohort.arm_ids.copy().astype(object)
    ids[0] = EVIL
    groups = cohort.risk_groups.astype(object)
    groups[groups == "medium"] = "<b>medium</b>"
    return RMABDataset(
        cohort.problem,
        Trajectories(states[None], calls[None], 2, 2),
        arm_ids=np.array(ids, dtype=str),
        state_names=["non-adherent", "adherent"],
        risk_groups=np.array(groups, dtype=str),
        attrs={"source_logs": "/home/someone/private/<i>logs&.csv", "prior_strength": 15.967496800324,
               "settings": '{"rate": 0.123456789, "skip": null, "move_from": "low"}',
               "last_logged_states": "[" + ", ".join(["1"] * 40) + "]"},
    )


def fake_fit(dataset, draws, *, method="nuts", problems=()):
    """A FitResult whose posterior holds the given reward draws (chains, draws, N, M)."""
    idata = az.from_dict(
        posterior={"rewards": draws},
        dims={"rewards": ["arm", "state"]},
        coords={"arm": list(dataset.arm_ids), "state": list(dataset.state_names)},
    )
    idata.posterior.attrs.update(temperature=0.1, kind="bernoulli", bayes_rmab_model_source="C:\\Users\\me\\model.py")
    return FitResult(idata, method, "monotone", list(problems))


@pytest.fixture(scope="module")
def draws(dataset):
    rng = np.random.default_rng(3)
    increments = rng.gamma(2.0, 0.1, size=(2, 50, dataset.problem.n_arms))
    return np.stack([np.zeros_like(increments), increments], axis=-1)  # (chain, draw, N, M)


@pytest.fixture(scope="module")
def check(dataset):
    """A predictive check built by hand: continuous simulations, so each range bound is one simulation.

    Share-called rows 0..7 (pooled, then per group), calls per week for 6 weeks and pooled, weeks
    over budget.  Row 0 lies above every simulation, row 1 below, row 2 exactly on the lower bound
    (inside), row 3 just under it (outside), row 4 never had a decision.
    """
    rng = np.random.default_rng(0)
    groups, states = ["all", "low", "<b>medium</b>", "high"], list(dataset.state_names)
    rows = [(CHECKS[0], g, s, None) for g in groups for s in states]
    rows += [(CHECKS[1], "all", None, t) for t in range(6)] + [(CHECKS[1], "all", None, None),
                                                               (CHECKS[2], "all", None, None)]
    simulated = rng.uniform(0.05, 0.25, size=(SIMULATIONS, len(rows)))
    observed = np.quantile(simulated, 0.5, axis=0)
    ordered = np.sort(simulated, axis=0)
    k = int(np.ceil(0.025 * SIMULATIONS))  # 5: the 5th smallest simulation is the lower bound
    observed[0] = simulated[:, 0].max() + 0.01
    observed[1] = simulated[:, 1].min() - 0.01
    observed[2] = ordered[k - 1, 2]
    observed[3] = (ordered[k - 2, 3] + ordered[k - 1, 3]) / 2
    observed[4], simulated[:, 4] = np.nan, np.nan
    table = pd.DataFrame({
        "check": [r[0] for r in rows], "group": [r[1] for r in rows],
        "state": pd.array([r[2] for r in rows], dtype=object),
        "time": pd.array([r[3] for r in rows], dtype="Int64"),
        "decisions": np.where(np.isfinite(observed), 10, 0),
    })
    with np.errstate(invalid="ignore"):
        table["observed"] = observed
        table["predictive_mean"] = simulated.mean(0)
        table["q05"], table["q95"] = np.quantile(simulated, [0.05, 0.95], axis=0)
        table["p_value"] = (simulated >= observed).mean(0)
    return PPCResult(table[list(COLUMNS)], simulated, np.zeros((1, 6), int), np.zeros((SIMULATIONS, 1, 6), int),
                     np.arange(SIMULATIONS), 2, "bernoulli", 0.1, 0)


@pytest.fixture(scope="module")
def plan(dataset):
    """A plan that calls the two high-risk beneficiaries."""
    groups = np.asarray(dataset.risk_groups)
    called = groups == "high"
    table = pd.DataFrame({
        "id": dataset.arm_ids, "risk_group": groups, "state": np.zeros(6, int), "call": called,
        "probability_in_top_k": called.astype(float), "index_mean": np.arange(6.0),
        "index_5%": np.zeros(6), "index_95%": np.ones(6),
    })
    return CallPlan(table, called, called.astype(float), np.arange(6.0), np.zeros((6, 2)))


@pytest.fixture(scope="module")
def full(tmp_path_factory, dataset, draws, check, plan):
    """One complete report (check, plan, current rule): its numbers, page and CSV."""
    result = fake_fit(dataset, draws)
    folder = tmp_path_factory.mktemp("report")
    html_path, csv_path = write_report(folder / "r.html", result, dataset, ppc=check, plan=plan,
                                       current_rule_plan={"low": 2})
    numbers = report_numbers(result, dataset, ppc=check, plan=plan, current_rule_plan={"low": 2})
    return numbers, html_path.read_text(encoding="utf-8"), pd.read_csv(csv_path, keep_default_na=False,
                                                                        na_values=[""]), html_path


def test_self_contained_and_escaped(full):
    _, page, _, _ = full
    assert "http://" not in page and "https://" not in page
    sources = re.findall(r"src=['\"]([^'\"]*)", page)
    assert len(sources) == 2 and all(s.startswith("data:image/png;base64,") for s in sources)
    assert "<script" not in page and "<link" not in page
    assert "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;&amp;" in page  # the hostile id, escaped
    assert "&lt;b&gt;medium&lt;/b&gt;" in page and "<b>medium</b>" not in page
    assert "90% credible interval" in page


def test_a_large_cohort_lists_the_top_and_bottom_and_points_to_the_csv(full, monkeypatch):
    """Above PAGE_BENEFICIARIES the page lists the highest and lowest half of that many (here 4 of 6: the 2
    highest and 2 lowest by estimate), and the calls up to PAGE_CALLS; every beneficiary stays in the CSV."""
    from bayes_rmab.workflow import report_html

    numbers, _, table, _ = full
    monkeypatch.setattr(report_html, "PAGE_BENEFICIARIES", 4)
    monkeypatch.setattr(report_html, "PAGE_CALLS", 1)
    page = report_html.render_html(numbers)
    arms = table[table["level"] == "beneficiary"].sort_values("mean", ascending=False, kind="stable")
    section = page[page.index("<h2>Per beneficiary</h2>"):page.index("<h2>", page.index("<h2>Per beneficiary</h2>") + 5)]
    listed = [name for name in arms["id"] if f"<td>{report_html._e(name)}</td>" in section]
    assert listed == list(arms["id"].iloc[[0, 1, -2, -1]])
    assert "all 6 are in the CSV file" in section and len(arms) == 6
    calls = page[page.index("The 1 of the 2 beneficiaries to call most certain"):]
    calls = calls[:calls.index("</details>")]
    assert calls.count("<td>high</td>") == 1  # one row: the calls are the two high-risk beneficiaries


def test_numbers_are_the_posterior_quantiles(full, dataset, draws):
    """The numbers come as data (no HTML parsed); the CSV carries them to 7 significant digits."""
    numbers, page, table, _ = full
    flat = draws.reshape(-1, *draws.shape[2:])
    difference = flat[:, :, 1] - flat[:, :, 0]  # (D, N)
    want = np.stack([difference.mean(0), np.median(difference, 0), *np.quantile(difference, [0.05, 0.95], axis=0)], 1)
    arms = numbers.differences[numbers.differences["level"] == "beneficiary"]
    np.testing.assert_allclose(arms[["mean", "median", "q05", "q95"]].to_numpy(), want, rtol=1e-12)
    assert arms["id"].tolist() == list(dataset.arm_ids)
    groups = numbers.differences[numbers.differences["level"] == "group"].set_index("id")
    assert groups.index.tolist() == ["low", "<b>medium</b>", "high"]  # first appearance, as written
    for group in groups.index:
        per_draw = difference[:, np.asarray(dataset.risk_groups) == group].mean(axis=1)
        np.testing.assert_allclose(groups.loc[group, ["q05", "q95"]].to_numpy(float),
                                   np.quantile(per_draw, [0.05, 0.95]), rtol=1e-12)
    assert tuple(table.columns) == CSV_COLUMNS
    csv_arms = table[table["level"] == "beneficiary"]
    np.testing.assert_allclose(csv_arms[["mean", "median", "q05", "q95"]].to_numpy(), want, rtol=5e-7)
    written = re.findall(r"\d+\.\d+", full[3].with_suffix(".csv").read_text())
    assert written and max(len(re.sub(r"\D", "", t).lstrip("0")) for t in written) <= 7  # significant digits
    # the contrast sentence and the page's interval follow the same numbers
    contrast = numbers.contrasts.iloc[0]
    ranked = groups.sort_values("mean", ascending=False)
    assert (contrast["highest"], contrast["lowest"]) == (ranked.index[0], ranked.index[-1])
    assert contrast["separated"] == bool(ranked["q05"].iloc[0] > ranked["q95"].iloc[-1])
    low = groups.loc["low"]
    assert f"{low['q05']:.3g} to {low['q95']:.3g}" in page


def test_model_check_range_agrees_with_the_flags(full, check):
    """Reference: each bound found by trying every simulated value, and the flags by counting."""
    numbers, page, _, _ = full
    got = model_check(check)
    assert got.rates.equals(numbers.check.rates) and got.flagged.equals(numbers.check.flagged)
    simulated, observed = check.simulated, check.table["observed"].to_numpy(float)
    level = got.level
    for r in range(len(check.table)):
        values = simulated[:, r]
        if not np.isfinite(observed[r]):
            continue
        low = min(v for v in values if np.mean(values <= v) >= level / 2)
        high = max(v for v in values if np.mean(values >= v) >= level / 2)
        outside = np.mean(values >= observed[r]) < level / 2 or np.mean(values <= observed[r]) < level / 2
        assert outside == (not low <= observed[r] <= high)
        if r < len(got.rates):
            row = got.rates.iloc[r]
            assert (row["low"], row["high"]) == (low, high)
            assert row["position"] == ("above" if observed[r] > high else "below" if observed[r] < low else "inside")
    assert got.rates["position"].tolist()[:5] == ["above", "below", "inside", "below", "no decisions"]
    # a Bernoulli fit's budget row is described, not counted (`PPCResult.counted`)
    counted = check.table["check"].to_numpy() != "steps over the budget"
    assert len(got.flagged) == int(counted[check.table.index.get_indexer(check.flagged().index)].sum())
    assert got.checked == int((np.isfinite(observed) & counted).sum())
    assert got.over_budget == pytest.approx((observed[-1], simulated[:, -1].mean()), rel=1e-12)
    # in words on the page: no p-values, no "pull", no observation model's name
    assert "above the range" in page and "below the range" in page and "inside the range" in page
    words = re.sub(r"data:image/png;base64,[^'\"]*", "", page)  # the text, without the figures' bytes
    assert "p-value" not in words and "pull" not in words.lower() and "kind=" not in words
    assert "middle 95% of 200 simulated experts" in page


def test_plan_comparison_with_current_rule(full):
    """The plan calls two high-risk beneficiaries; the rule would call two low-risk ones."""
    numbers, page, _, _ = full
    comparison = numbers.plan
    assert comparison.budget == 2 and comparison.moved == 2.0
    groups = comparison.groups.set_index("risk_group")
    assert groups["learned"].to_dict() == {"low": 0, "<b>medium</b>": 0, "high": 2}
    assert groups["change"].to_dict() == {"low": -2.0, "<b>medium</b>": 0.0, "high": 2.0}
    assert list(zip(comparison.moves["risk_group"], comparison.moves["change"])) == [("low", -2.0), ("high", 2.0)]
    assert comparison.called["state"].tolist() == ["non-adherent"] * 2
    assert "about 2 of next week&#x27;s 2 calls would move: 2 fewer to the low group; 2 more to the high group" in page


def test_provenance_is_readable(full, dataset):
    numbers, page, _, _ = full
    values = dict(zip(numbers.provenance["setting"], numbers.provenance["value"]))
    assert values["source_logs"] == "<i>logs&.csv"  # the file name, not where it lay
    assert values["prior_strength"] == "15.97" and values["temperature"] == "0.1"
    assert values["settings"] == "rate: 0.1235; move_from: low"
    assert values["last_logged_states"] == "40 values (kept in the file)"
    assert values["model_source"] == "model.py"
    assert "/home/someone" not in page and "Users" not in page and "{&quot;" not in page
    assert "<td>source logs</td><td>&lt;i&gt;logs&amp;.csv</td>" in page  # escaped, in two narrow columns
    again = provenance(dataset, fake_fit(dataset, np.zeros((1, 1, 6, 2))))
    assert again[again["source"] == "dataset"].equals(numbers.provenance[numbers.provenance["source"] == "dataset"])


class _Layout(HTMLParser):
    """Each table's enclosing element, the images' classes, the viewport tag and the style sheet."""

    def __init__(self):
        super().__init__()
        self.open, self.table_parents, self.images, self.viewport, self.style, self._in_style = [], [], [], None, "", False

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "table":
            self.table_parents.append(self.open[-1] if self.open else None)
        if tag == "img":
            self.images.append(attrs.get("class", ""))
        if tag == "meta" and attrs.get("name") == "viewport":
            self.viewport = attrs.get("content", "")
        self._in_style = tag == "style"
        if tag not in ("img", "meta", "br", "input"):
            self.open.append((tag, attrs.get("class", "")))

    def handle_endtag(self, tag):
        if self.open and self.open[-1][0] == tag:
            self.open.pop()
        self._in_style = False

    def handle_data(self, data):
        if self._in_style:
            self.style += data


def _css_pixels(value: str) -> float:
    number, unit = re.fullmatch(r"([\d.]+)(px|em|rem|%|vw)?", value.strip()).groups()
    return float(number) * {"px": 1, "em": 16, "rem": 16}.get(unit, 0)  # % and vw follow the screen


def test_page_reads_on_a_phone(full):
    """What makes the page fit a 420 px screen, checked in the HTML (docs/screenshot_report.py checks it in a
    browser): a viewport tag, every table in a sideways-scrolling box, images that shrink, no fixed width
    (or min-width) wider than a phone."""
    _, page, _, _ = full
    layout = _Layout()
    layout.feed(page)
    assert layout.viewport and "width=device-width" in layout.viewport
    assert layout.table_parents and all(parent == ("div", "scroll") for parent in layout.table_parents)
    rules = dict(re.findall(r"([^{}]+)\{([^{}]*)\}", re.sub(r"@media[^{]*\{", "", layout.style)))
    rules = {selector.strip(): body for selector, body in rules.items()}
    assert re.search(r"overflow-x:\s*auto", rules[".scroll"])
    assert re.search(r"max-width:\s*100%", rules["img"]) and re.search(r"height:\s*auto", rules["img"])
    widths = re.findall(r"(?<![-\w])(width|min-width):\s*([^;]+);", layout.style)
    too_wide = [(name, value) for name, value in widths if _css_pixels(value) > 420]
    assert widths and not too_wide
    assert not re.search(r"\swidth=", page)  # no width attributes on images or tables


def test_problems_are_explained(tmp_path, dataset, draws):
    # the plain words follow the problem's code (bayes_rmab.inference.diagnostics), not its wording
    result = fake_fit(dataset, draws, problems=[Problem("rhat", "R-hat up to 1.200 (> 1.01): the chains disagree; "
                                                        "run longer", "rewards[B0001, adherent]")])
    numbers = report_numbers(result, dataset)
    assert not numbers.verdict.trusted and numbers.verdict.codes == ("rhat",)
    html_path, csv_path = write_report(tmp_path / "r.html", result, dataset)
    page = html_path.read_text(encoding="utf-8")
    assert "Not yet." in page and "1 reason not to rely" in page
    assert "Independent runs of the sampler ended in different places" in page
    assert "R-hat up to 1.200" in page
    assert set(pd.read_csv(csv_path)["reasons"]) == {"rhat"}


def test_map_is_called_a_point_estimate(tmp_path, dataset, draws):
    result = fake_fit(dataset, draws[:1, :1], method="map")
    numbers = report_numbers(result, dataset)
    assert numbers.overview.point_estimate and numbers.uncertainty is None
    assert numbers.contrasts["separated"].isna().all()
    html_path, csv_path = write_report(tmp_path / "r.html", result, dataset)
    page = html_path.read_text(encoding="utf-8")
    assert "point estimate" in page and "No warning signs." in page
    assert "1 posterior draw<" in page and "(s)" not in page and "(ies)" not in page
    assert pd.read_csv(csv_path)[["q05", "q95"]].isna().all().all()


def test_refuses_to_overwrite(tmp_path, dataset, draws):
    result = fake_fit(dataset, draws[:1, :2], method="map")
    (tmp_path / "r.csv").write_text("keep")
    with pytest.raises(FileExistsError, match="r.csv"):
        write_report(tmp_path / "r.html", result, dataset)
    assert (tmp_path / "r.csv").read_text() == "keep" and not (tmp_path / "r.html").exists()
    write_report(tmp_path / "r.html", result, dataset, overwrite=True)
    assert (tmp_path / "r.csv").read_text() != "keep"


@pytest.fixture
def docs_screenshot():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[2] / "docs" / "screenshot_report.py"
    spec = importlib.util.spec_from_file_location("docs_screenshot", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_nothing_is_cut_off_in_a_phone_browser(full, docs_screenshot):
    """In headless Chromium at 420 px (phone emulation), where playwright and Chromium are installed."""
    pytest.importorskip("playwright.sync_api")
    if docs_screenshot.find_browser() is None:
        pytest.skip("no Chromium on PATH")
    args = docs_screenshot.parse_args([str(full[3]), "--widths", "420", "--measure-only"])
    (found,) = docs_screenshot.main(args).values()
    assert found["viewport"] == 420 and found["width"] <= 420 and not found["too_wide"], found
    assert min(docs_screenshot.text_size(f) for f in found["figures"]) >= 9.0  # CSS px of the smallest text
