"""The intervals hold in the programme's own situation (a smaller version of
``examples/programme_coverage.py``, whose 20-dataset table is in the README).

Six programmes of 45 beneficiaries in three risk groups, 26 weeks of logs under a rule that calls
some states far more than others, experts naming exactly K a week; each fitted with the defaults
(hierarchical transitions, calls help, exact-K), NUTS 2 x (500 + 500).  Checked: the share of the
270 arms' 90% intervals that contain the truth is at least 0.80 (nominal 0.90; the standard error
over six datasets is about 0.03, so a correct posterior fails with probability well under 1%), and
at least 13 of the 18 groups' intervals contain their truth (Binomial(18, 0.9): P(X <= 12) = 0.006).
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.mark.slow
def test_default_intervals_cover_in_the_programme_situation(tmp_path):
    spec = importlib.util.spec_from_file_location("programme_coverage", EXAMPLES / "programme_coverage.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    import bayes_rmab as br

    study.method_for = lambda name, config, args: br.NUTS(num_chains=2, num_warmup=500, num_samples=500)
    results = study.main(study.parse_args(["--datasets", "6", "--first", "100", "--configs", study.DEFAULT,
                                           "--out", str(tmp_path)]))
    runs = results["runs"]
    assert len(runs) == 6
    arms = np.mean([float(r["arm_coverage"]) for r in runs])
    groups = int(round(sum(3 * float(r["group_coverage"]) for r in runs)))
    assert arms >= 0.80, runs
    assert groups >= 13, runs
