"""Verdicts on the paper's claims, computed from a `jaxbrace reproduce` summary.

Pure functions of the summary dict (no rollouts), so the logic is unit-tested on
synthetic summaries. A claim is tested on the baseline and on every sensitivity variant
(`summary["sensitivity"]`); its verdict says how often it held:

- "holds" / "does not hold": the same outcome in every tested run;
- an ordering claim (A smaller than B) whose outcome changes inside the sensitivity
  table is "no material difference": the order is set by an unstated parameter;
- any other claim whose outcome changes is "depends on the unstated parameters".
"""

from typing import NamedTuple

from .paper import SGP
from .paper import TABLE5 as PAPER_TABLE5

HOLDS, FAILS = "holds", "does not hold"
NO_DIFFERENCE = "no material difference"
DEPENDS = "depends on the unstated parameters"

# "Much better" position tracking: the NPIC error below this fraction of PIC's. The
# paper's rows have NPIC at 0.05-0.19 of PIC; any factor between 0.2 and 0.99 gives the
# same verdicts on our runs (NPIC and PIC agree to 0.01 percentage points).
MUCH_BETTER_FACTOR = 0.5
POSITION_CRITERION_PCT = 4.0  # design criteria, paper Section 4.3
IMPEDANCE_CRITERION_PCT = 1.0
SAME_REL_TOL = 0.01  # "the same number": within 1 % of its value
IMPEDANCE_KEYS = ("mass_mpe", "damping_mpe", "stiffness_mpe")


class Verdict(NamedTuple):
    verdict: str
    n_true: int
    n_tested: int
    differs: tuple  # labels of the tested runs whose outcome differs from the first run's
    untested: tuple  # labels where the outcome could not be evaluated (e.g. diverged)


def robust_verdict(outcomes, mixed=NO_DIFFERENCE) -> Verdict:
    """outcomes: [(label, True | False | None)], the first being the baseline."""
    tested = [(label, bool(o)) for label, o in outcomes if o is not None]
    untested = tuple(label for label, o in outcomes if o is None)
    if not tested:
        return Verdict("not tested", 0, 0, (), untested)
    n_true = sum(o for _, o in tested)
    verdict = HOLDS if n_true == len(tested) else FAILS if n_true == 0 else mixed
    first = tested[0][1]
    return Verdict(verdict, n_true, len(tested), tuple(label for label, o in tested[1:] if o != first), untested)


def robustness_text(v: Verdict) -> str:
    if v.n_tested == 0:
        return "not tested"
    n_var = v.n_tested - 1
    text = f"true in {v.n_true} of {v.n_tested} runs (baseline and {n_var} sensitivity variant{'s' * (n_var != 1)})"
    if n_var == 0:
        text += "; baseline only (quick run: no sensitivity variants)"
    elif v.differs:
        text += f"; the outcome differs from the baseline's in {len(v.differs)} of {n_var}: {', '.join(v.differs)}"
    else:
        text += "; the same outcome in every variant"
    if v.untested:
        text += f"; not evaluable (diverged) in {', '.join(v.untested)}"
    return text


def fmt(x, digits=3):
    """digits significant digits; exponent below 1e-2 and from 1e5; whole numbers without decimals."""
    if x is None:
        return "-"
    x = float(x)
    if x != 0 and (abs(x) < 1e-2 or abs(x) >= 1e5):
        return f"{x:.{digits - 1}e}"
    if abs(x) < 1:
        return f"{x:.{digits}g}"
    if x == round(x):
        return f"{x:.0f}"
    return f"{x:.{max(digits - len(str(int(abs(x)))), 0)}f}"


def span(values, digits=3):
    values = [float(v) for v in values]
    lo, hi = min(values), max(values)
    return fmt(lo, digits) if fmt(lo, digits) == fmt(hi, digits) else f"{fmt(lo, digits)}-{fmt(hi, digits)}"


def _stable(row) -> bool:
    return row is not None and row["status"] != "diverged"


def sensitivity_runs(summary):
    """[(label, {controller: row})] in table order; the baseline first."""
    runs = {}
    for r in summary["sensitivity"]:
        label = "baseline" if r["parameter"] == "baseline" else f"{r['parameter']} = {r['value']}"
        runs.setdefault(label, {})[r["controller"]] = r
    return list(runs.items())


def paper_range(controller, gain_set, index):
    """(min, max) over the rings of a paper Table 5 column (0 pos, 1 mass, 2 damping, 3 stiffness)."""
    v = [PAPER_TABLE5[(s, controller, gain_set)][index] for s in SGP]
    return min(v), max(v)


def _paper(controller, gain_set, index, digits=3):
    lo, hi = paper_range(controller, gain_set, index)
    return f"{fmt(lo, digits)}-{fmt(hi, digits)}"


def _outcomes(summary, test):
    out = []
    for label, run in sensitivity_runs(summary):
        out.append((label, test(run)))
    return out


# --- the claims --------------------------------------------------------------------------

def claim_position_set1(summary):
    def test(run):
        pic, n1 = run.get("PIC"), run.get("NPIC set1")
        if not (_stable(pic) and _stable(n1)):
            return None
        return n1["position_mpe"] < MUCH_BETTER_FACTOR * pic["position_mpe"]

    v = robust_verdict(_outcomes(summary, test), mixed=DEPENDS)
    base = dict(sensitivity_runs(summary))["baseline"]
    gaps = [abs(r["NPIC set1"]["position_mpe"] - r["PIC"]["position_mpe"]) for _, r in sensitivity_runs(summary)
            if _stable(r.get("PIC")) and _stable(r.get("NPIC set1"))]
    gains = summary.get("gain_sets", {}).get("set1")
    gain_text = f"With |K| <= {max(abs(g) for g in gains):.3g}" if gains else "With gain set 1"
    why = (f"test: NPIC error < {MUCH_BETTER_FACTOR:g} x PIC's (mean over rings). Baseline: NPIC "
           f"{fmt(base['NPIC set1']['position_mpe'], 4)} % vs PIC {fmt(base['PIC']['position_mpe'], 4)} %, final "
           f"{fmt(base['NPIC set1']['position_final_error_pct'], 4)} % and {fmt(base['PIC']['position_final_error_pct'], 4)} % "
           f"(the steady-state bound K_T/(K_T+K_d) = {fmt(summary['steady_state_bound_pct'], 4)} %); |NPIC - PIC| <= "
           f"{fmt(max(gaps), 2)} percentage points in every run. {robustness_text(v)}. {gain_text} the correction "
           "terms of Eq. (39) are small, and at steady state a consistent RLS estimate (K^ e = F_e) makes "
           "K_d e = F_e whatever K3 is.")
    return ("NPIC with gain set 1 tracks position much better than PIC (paper: NPIC "
            f"{_paper('NPIC', 'set1', 0)} % vs PIC {_paper('PIC', 'set1', 0, 3)} %)", v.verdict, why)


def claim_damping_stiffness_set1(summary):
    def test_part(key):
        def test(run):
            pic, n1 = run.get("PIC"), run.get("NPIC set1")
            if not (_stable(pic) and _stable(n1)):
                return None
            return n1[key] < pic[key]
        return test

    def test(run):
        d, s = test_part("damping_mpe")(run), test_part("stiffness_mpe")(run)
        return None if d is None or s is None else (d and s)

    v = robust_verdict(_outcomes(summary, test))
    vd = robust_verdict(_outcomes(summary, test_part("damping_mpe")))
    vs = robust_verdict(_outcomes(summary, test_part("stiffness_mpe")))
    base = dict(sensitivity_runs(summary))["baseline"]
    rel = [abs(r["NPIC set1"][k] - r["PIC"][k]) / r["PIC"][k] * 100 for _, r in sensitivity_runs(summary)
           for k in ("damping_mpe", "stiffness_mpe") if _stable(r.get("PIC")) and _stable(r.get("NPIC set1"))
           and r["PIC"][k] > 0]
    why = (f"test: NPIC's damping and stiffness errors both below PIC's (means over rings). Baseline: damping "
           f"{fmt(base['NPIC set1']['damping_mpe'], 4)} vs {fmt(base['PIC']['damping_mpe'], 4)} %, stiffness "
           f"{fmt(base['NPIC set1']['stiffness_mpe'], 4)} vs {fmt(base['PIC']['stiffness_mpe'], 4)} %. "
           f"{robustness_text(v)}. Damping alone: NPIC smaller in {vd.n_true} of {vd.n_tested}; stiffness alone: "
           f"in {vs.n_true} of {vs.n_tested}. The two controllers differ by {span(rel, 2)} % of PIC's value. "
           f"The paper's levels (damping {_paper('NPIC', 'set1', 2)} vs {_paper('PIC', 'set1', 2)} %, stiffness "
           f"{_paper('NPIC', 'set1', 3)} vs {_paper('PIC', 'set1', 3)} %) are not reached: ours are set by how fast "
           "RLS converges from theta(0) during the move (see sensitivity).")
    return "NPIC set 1 has smaller damping and stiffness errors than PIC", v.verdict, why


def claim_mass_set1(summary):
    def test(run):
        pic, n1 = run.get("PIC"), run.get("NPIC set1")
        if not (_stable(pic) and _stable(n1)):
            return None
        return n1["mass_mpe"] > pic["mass_mpe"]

    v = robust_verdict(_outcomes(summary, test))
    base = dict(sensitivity_runs(summary))["baseline"]
    why = (f"test: NPIC's mass error above PIC's (means over rings). Baseline: {fmt(base['NPIC set1']['mass_mpe'], 4)} "
           f"vs {fmt(base['PIC']['mass_mpe'], 4)} % (paper {_paper('NPIC', 'set1', 1, 2)} vs "
           f"{_paper('PIC', 'set1', 1, 2)} %). {robustness_text(v)}.")
    return "NPIC set 1 has a larger mass error than PIC", v.verdict, why


def claim_set2(summary):
    def test(run):
        pic, n2 = run.get("PIC"), run.get("NPIC set2")
        if n2 is None or pic is None:
            return None
        return bool(_stable(n2) and _stable(pic) and n2["mass_mpe"] < IMPEDANCE_CRITERION_PCT
                    and n2["position_mpe"] > pic["position_mpe"])

    v = robust_verdict(_outcomes(summary, test), mixed=DEPENDS)
    runs = sensitivity_runs(summary)
    status = {r["NPIC set2"]["status"] for label, r in runs if label == "baseline"}
    stable = [(label, r) for label, r in runs if _stable(r.get("NPIC set2"))]
    parts = [f"test: NPIC set 2 stable, its mass error < {IMPEDANCE_CRITERION_PCT:g} % and its position error "
             f"above PIC's. Baseline status: {', '.join(sorted(status))}. {robustness_text(v)}. NPIC set 2 is stable "
             f"in {len(stable)} of {len(runs)} runs" + (f": {'; '.join(label for label, _ in stable)}." if stable else ".")]
    p_n2, p_pic = _paper("NPIC", "set2", 0), _paper("PIC", "set2", 0)
    for label, r in stable:
        n2, pic = r["NPIC set2"], r["PIC"]
        order = ("smaller than PIC's: the reverse of the paper's set-2 rows"
                 if n2["position_mpe"] < pic["position_mpe"] else "larger than PIC's, as in the paper's set-2 rows")
        parts.append(f"In '{label}' NPIC set 2's position error is {fmt(n2['position_mpe'], 3)} % (final "
                     f"{fmt(n2['position_final_error_pct'], 3)} %) against PIC's {fmt(pic['position_mpe'], 3)} %, "
                     f"{order} (NPIC {p_n2} % vs PIC {p_pic} %); its impedance errors are "
                     f"{' / '.join(fmt(n2[k]) for k in IMPEDANCE_KEYS)} % because the estimator "
                     + ("is held at the desired values, not because NPIC drives it there."
                        if "frozen" in label else "moves little from its start."))
    parts.append("With theta(0) = 0, K2 (C_d - C^) e' is a large positive velocity feedback in the admittance "
                 "input when K2 is in the hundreds.")
    return (f"NPIC with gain set 2 tracks the mass to < {IMPEDANCE_CRITERION_PCT:g} % and stays stable, at a larger "
            "position error than PIC", v.verdict, " ".join(parts))


def _meets_criteria(row):
    return bool(_stable(row) and row["position_mpe"] < POSITION_CRITERION_PCT
                and max(row[k] for k in IMPEDANCE_KEYS) < IMPEDANCE_CRITERION_PCT)


def claim_criteria(summary):
    def test(run):
        rows = [run.get(c) for c in ("NPIC set1", "NPIC set2") if run.get(c) is not None]
        return any(_meets_criteria(r) for r in rows) if rows else None

    v = robust_verdict(_outcomes(summary, test), mixed=DEPENDS)
    rows = [r for _, run in sensitivity_runs(summary) for c, r in run.items() if c.startswith("NPIC") and _stable(r)]
    best_pos = min(rows, key=lambda r: r["position_mpe"]) if rows else None
    parts = [f"test: some NPIC run (set 1 or 2) with position error < {POSITION_CRITERION_PCT:g} % and every impedance "
             f"error < {IMPEDANCE_CRITERION_PCT:g} %. {robustness_text(v)}."]
    if best_pos is not None:
        label = "baseline" if best_pos["parameter"] == "baseline" else f"{best_pos['parameter']} = {best_pos['value']}"
        parts.append(f"The smallest position error of a stable NPIC run with the paper's gains is "
                     f"{fmt(best_pos['position_mpe'])} % ({best_pos['controller']}, {label}).")
    hk = summary.get("high_k3")
    if hk:
        good = [r for r in hk["rows"] if _stable(r) and r["position_mpe"] < POSITION_CRITERION_PCT]
        if good:
            parts.append(f"With K3 >= 1 (not the paper's gains) {len(good)} of {len(hk['rows'])} grid points get below "
                         f"{POSITION_CRITERION_PCT:g} %, at stiffness errors of {span([r['stiffness_mpe'] for r in good], 2)} %.")
    kt, kd = summary.get("torso_stiffness_x"), summary.get("desired_stiffness_x")
    if kt:
        e = POSITION_CRITERION_PCT / 100
        parts.append(f"At steady state a consistent estimator gives K^ = K_T (1 - e)/e, so e = {POSITION_CRITERION_PCT:g} % "
                     f"needs K^ = K_d = {fmt(kt * (1 - e) / e, 3)} N/m" + (f" ({fmt(kt * (1 - e) / e / kd, 3)} x the stated K_d)"
                                                                        if kd else "")
                     + ": the two criteria exclude each other at the stated K_d (see 'What does move position tracking').")
    return (f"The design criteria (position < {POSITION_CRITERION_PCT:g} %, impedance < {IMPEDANCE_CRITERION_PCT:g} %) "
            "are met by NPIC", v.verdict, " ".join(parts))


def claim_pic_rows_differ(summary):
    t5 = summary["table5"]
    keys = ("position_mpe",) + IMPEDANCE_KEYS
    same = all(
        all(_t5(t5, s, "PIC", "set1")[k] == _t5(t5, s, "PIC", "set2")[k] for k in keys) for s in SGP)
    p1, p2 = _paper("PIC", "set1", 0), _paper("PIC", "set2", 0)
    if same:
        return ("The paper's PIC rows differ between gain sets (position "
                f"{p1} % vs {p2} %)", "not reproducible by construction",
                "ours are identical (PIC has no K1-K3, and both rows come from one run); the paper does not say what "
                "changed between its two PIC runs.")
    return ("The paper's PIC rows differ between gain sets", HOLDS, "our two PIC rows differ (a different run).")


def claim_pic_window(summary):
    w = summary.get("window")
    lo, hi = paper_range("PIC", "set1", 0)
    claim = f"The paper's PIC position errors ({fmt(lo)}-{fmt(hi)} %) on our model"
    if not w:
        return claim, "not tested", "the window study was not run."
    t_lo, t_hi = w["window_for_paper_pic_s"]
    full = w["full_window_s"]
    if t_lo is None or t_hi is None:
        return claim, FAILS, "no averaging window gives them."
    verdict = f"reached with an averaging window of {t_lo:.2f}-{t_hi:.2f} s instead of {full:g} s"
    why = (f"the mean over [0, T] of our PIC error is {fmt(lo)} % at T = {t_lo:.2f} s and {fmt(hi)} % at T = "
           f"{t_hi:.2f} s (move {fmt(w['move_duration_s'])} s; {fmt(w['pic_at_full_window'], 4)} % over our {full:g} s, "
           f"{fmt(w['pic_at_longest_window'], 4)} % over {w['longest_window_s']:g} s). "
           f"Our three rings agree to {fmt(w.get('pic_ring_spread_at_full_window', 0.0), 2)} percentage points, so each of "
           "the paper's rows needs its own window. "
           f"At those windows NPIC set 1 gives {span(w['npic_at_paper_pic_windows'], 3)} %, within "
           f"{fmt(w['max_abs_npic_minus_pic'], 2)} percentage points of PIC at every window: a shorter window can "
           "explain the paper's PIC rows, not its NPIC-PIC gap. The move duration is also unstated and trades off "
           "against the window (sensitivity table). Figure `reproduction/window_position.png`, "
           "`reproduction/window_position.csv`.")
    return claim, verdict, why


def claim_npic_position(summary):
    lo, hi = paper_range("NPIC", "set1", 0)
    claim = f"The paper's NPIC position errors ({fmt(lo)}-{fmt(hi)} %) can be reached by some K1-K3 on our model"
    hk = summary.get("high_k3")
    if not hk:
        return claim, "not tested", "the K3 >= 1 grid was not run (quick run)."
    rows = hk["rows"]
    good = [r for r in rows if _stable(r) and r["position_mpe"] < POSITION_CRITERION_PCT]
    n_div = sum(not _stable(r) for r in rows)
    if not good:
        return claim, FAILS, f"none of {len(rows)} K3 >= 1 grid points gets below {POSITION_CRITERION_PCT:g} %."
    k3s = sorted({r["k3"] for r in good})
    verdict = f"only with K3 >= {fmt(min(k3s), 3)}, at stiffness-estimate errors of {span([r['stiffness_mpe'] for r in good], 2)} %"
    ref = hk["reference"]
    ratio = [r["stiffness_final_n_per_m"] / r["force_over_error_n_per_m"] for r in good]
    why = (f"{len(good)} of {len(rows)} grid points with K3 in {{{', '.join(fmt(k) for k in hk['k3_values'])}}} "
           f"({n_div} diverged) reach {span([r['position_mpe'] for r in good], 2)} % position error; the cost: K^ "
           f"ends at {span([r['stiffness_final_n_per_m'] for r in good], 2)} N/m (K_d "
           f"{fmt(hk['desired_stiffness'])}; K^ / (F/e) at the end = {span(ratio, 3)}), peak force / 6 cm^2 "
           f"{span([r['peak_pressure_kpa'] for r in good], 3)} kPa (PIC "
           f"{fmt(ref['pic_peak_pressure_kpa'])}). Gain set 1 gives "
           f"{fmt(dict(sensitivity_runs(summary))['baseline']['NPIC set1']['position_mpe'], 4)} %; see 'Gains with K3 >= 1'.")
    return claim, verdict, why


def _t5(t5, ring, controller, gain_set):
    return next(r for r in t5 if r["ring"] == ring and r["controller"] == controller and r["gain_set"] == gain_set)


CLAIMS = (claim_position_set1, claim_damping_stiffness_set1, claim_mass_set1, claim_set2, claim_criteria,
          claim_pic_rows_differ, claim_pic_window, claim_npic_position)


def verdicts(summary):
    """[(claim, verdict, why)] for every claim, from the summary of a run."""
    return [c(summary) for c in CLAIMS]


# --- computed sentences outside the verdict table ----------------------------------------

def integrator_comparison(summary, alternative="rk4", rel_tol=SAME_REL_TOL):
    """Baseline vs the integrator variant, per stable controller and metric: rows with `same`."""
    runs = dict(sensitivity_runs(summary))
    alt = runs.get(f"integrator = {alternative}")
    if alt is None:
        return []
    rows = []
    for c, base in runs["baseline"].items():
        other = alt.get(c)
        if not (_stable(base) and _stable(other)):
            continue
        for k in ("position_mpe", "position_final_error_pct") + IMPEDANCE_KEYS:
            rel = abs(other[k] - base[k]) / abs(base[k]) if base[k] else float("inf")
            rows.append(dict(controller=c, metric=k, baseline=base[k], alternative=other[k], rel_change=rel,
                             same=bool(rel <= rel_tol)))
    return rows


_METRIC_NAMES = dict(position_mpe="position", position_final_error_pct="final position", mass_mpe="mass",
                     damping_mpe="damping", stiffness_mpe="stiffness")


def integrator_sentence(summary, alternative="rk4", rel_tol=SAME_REL_TOL):
    """What the alternative integrator leaves the same and what it changes, in words."""
    rows = integrator_comparison(summary, alternative, rel_tol)
    if not rows:
        return f"{alternative.upper()} was not run (quick run)"
    order = list(_METRIC_NAMES)
    metrics = sorted({r["metric"] for r in rows}, key=order.index)
    same = [m for m in metrics if all(r["same"] for r in rows if r["metric"] == m)]
    differ = [m for m in metrics if m not in same]
    parts = []
    if same:
        worst = max(r["rel_change"] for r in rows if r["metric"] in same)
        parts.append(f"{alternative.upper()} gives the same {', '.join(_METRIC_NAMES[m] for m in same)} errors "
                     f"(within {rel_tol * 100:g} % of their values; largest change {worst * 100:.2g} %)")
    if differ:
        d = [r for r in rows if r["metric"] in differ]
        per = []
        for c in dict.fromkeys(r["controller"] for r in d):
            per.append(f"{c}: " + ", ".join(f"{_METRIC_NAMES[r['metric']]} {r['baseline']:.2f} -> "
                                             f"{r['alternative']:.2f}" for r in d if r["controller"] == c) + " %")
        parts.append(f"{'but' if same else alternative.upper() + ' gives'} not the same "
                     f"{', '.join(_METRIC_NAMES[m] for m in differ)} errors: they change by "
                     f"{span([r['rel_change'] * 100 for r in d], 2)} % of their values ({'; '.join(per)})")
    return " ".join(parts) + " (sensitivity table)"


def sensitivity_reading(summary):
    """The sentence under the sensitivity table, from its rows."""
    bound = summary["steady_state_bound_pct"]
    runs = sensitivity_runs(summary)
    fin = [r[c]["position_final_error_pct"] for _, r in runs for c in ("PIC", "NPIC set1") if _stable(r.get(c))]
    others = [(label, r["NPIC set2"]) for label, r in runs if _stable(r.get("NPIC set2"))]
    base = dict(runs)["baseline"]["PIC"]["position_mpe"]
    moved = [label for label, r in runs if _stable(r.get("PIC")) and abs(r["PIC"]["position_mpe"] - base) > 0.1]
    n_var = len(runs) - 1
    text = (f"Reading: the final position error of every stable PIC and NPIC set 1 run ({len(fin)} runs) is "
            f"{span(fin, 5)} % (the bound K_T/(K_T+K_d) = {fmt(bound, 5)} %)"
            + (" whatever the estimator settings, integrator, torso mass or move duration" if n_var else
               " (quick run: baseline only)"))
    if others:
        text += "; the stable NPIC set 2 run" + ("s end" if len(others) > 1 else " ends") + " at " + ", ".join(
            f"{fmt(r['position_final_error_pct'])} % ({label})" for label, r in others)
    if n_var:
        text += (". PIC's mean position error moves by more than 0.1 percentage point only in: "
                 + (", ".join(moved) + " (the time spent at small errors changes)" if moved else "none"))
    stable = [(label, c, r[c]) for label, r in runs for c in ("PIC", "NPIC set1", "NPIC set2") if _stable(r.get(c))]
    text += ". The impedance errors are set by the estimator's start (theta(0), P(0)) and excitation"
    if n_var:
        lo_d = min(stable, key=lambda x: x[2]["damping_mpe"])
        lo_s = min(stable, key=lambda x: x[2]["stiffness_mpe"])
        text += (f"; the smallest damping error in the table ({fmt(lo_d[2]['damping_mpe'])} %) is {lo_d[1]} in "
                 f"'{lo_d[0]}', the smallest stiffness error ({fmt(lo_s[2]['stiffness_mpe'])} %) {lo_s[1]} in "
                 f"'{lo_s[0]}'")
        if "frozen" in lo_d[0] and "frozen" in lo_s[0]:
            text += (": an estimator started at the desired values that cannot move has near-zero errors by "
                     "construction, and that is the only run near the paper's small stiffness and damping errors")
    text += "."
    return text
