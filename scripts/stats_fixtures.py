#!/usr/bin/env python3
"""Writes experiments/tests/fixtures/stats_scipy.json: reference values of the suite's statistics
computed independently with scipy and statsmodels. Rerun after changing a case:
    pip install scipy statsmodels && python3 scripts/stats_fixtures.py
"""
import json, pathlib
import numpy as np
from scipy import stats
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.power import TTestPower

out = {"scipy": __import__("scipy").__version__, "statsmodels": __import__("statsmodels").__version__}
cases = [[0.1, -0.2, 0.3, 0.4, 0.0, 0.25], [1.2, 0.8, 2.1, 1.7, 0.9], [-0.5, 0.1, -0.3, -0.2, 0.05, -0.6, -0.1, 0.2, -0.4, -0.3]]
out["paired_t"] = []
for d in cases:
    d = np.array(d)
    r = stats.ttest_1samp(d, 0.0)
    lo, hi = stats.t.interval(0.95, len(d) - 1, loc=d.mean(), scale=stats.sem(d))
    out["paired_t"].append({"diffs": d.tolist(), "mean": d.mean(), "p": r.pvalue, "ci95": [lo, hi]})
ps = [[0.01, 0.04, 0.03, 0.2], [0.001, 0.5, 0.02, 0.04, 0.03, 0.9, 0.0049]]
out["holm"] = [{"p": p, "adjusted": multipletests(p, method="holm")[1].tolist()} for p in ps]
out["binomtest"] = [{"k": k, "n": n, "p": stats.binomtest(k, n, 0.5).pvalue} for k, n in [(2, 12), (0, 5), (7, 30), (40, 100)]]
tp = TTestPower()
out["power"] = [{"n": n, "alpha": 0.05, "power": 0.8, "effect": tp.solve_power(nobs=n, alpha=0.05, power=0.8)} for n in [3, 5, 10, 20]]
out["power_at"] = [{"n": n, "effect": e, "alpha": 0.05, "power": tp.power(effect_size=e, nobs=n, alpha=0.05)} for n, e in [(5, 1.0), (5, 2.0), (10, 0.5)]]
p = pathlib.Path(__file__).resolve().parent.parent / "experiments/tests/fixtures/stats_scipy.json"
p.write_text(json.dumps(out, indent=1) + "\n")
print(p)
