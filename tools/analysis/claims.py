"""The paper's conclusions as checks on the metrics (C1-C4, issue text).

Each claim is evaluated at every uncertainty sign that was flown and holds only if it
holds at all of them; the evidence string gives the numbers.
"""

from __future__ import annotations

C1_RATIO_MIN = 3.0
C1_FIXED_RMS_MAX_DEG = 0.01
C2_REL_RMS_MAX = 0.05
C3_SPREAD_MAX_S = 0.5
C4_RMS_RATIO_MAX = 2.0
C4_MAX_ERR_DEG = 0.2


def _by_sign(runs: list[dict]) -> dict[float, list[dict]]:
    out: dict[float, list[dict]] = {}
    for r in runs:
        out.setdefault(r["uncertainty"], []).append(r)
    return out


def _m(run: dict, key: str):
    v = run["metrics"].get(key)
    return v if not run["metrics"].get("lost") else None


def _fmt(v) -> str:
    return "lost/none" if v is None else f"{v:.4g}"


def claim_c1(s1: list[dict], s2: list[dict]) -> dict:
    ok, ev = True, []
    for sid, runs in (("1", s1), ("2", s2)):
        for u, group in sorted(_by_sign(runs).items()):
            rms = {r["controller"]: _m(r, "rms_err_deg") for r in group}
            tv = {r["controller"]: _m(r, "elev_tv_deg_per_s") for r in group}
            if any(v is None for v in rms.values()):
                ok = False
                ev.append(f"S{sid} u={u:+g}: a run was lost ({ {k: _fmt(v) for k, v in rms.items()} })")
                continue
            largest = max(rms, key=rms.get)
            c_largest = largest == "backstepping"
            c_precise = rms["fixed-time"] <= C1_FIXED_RMS_MAX_DEG
            part = (f"S{sid} u={u:+g}: rms ft={_fmt(rms['fixed-time'])} fin={_fmt(rms['finite-time'])} "
                    f"bs={_fmt(rms['backstepping'])} deg (largest: {largest})")
            good = c_largest and c_precise
            if sid == "2":
                ratio = rms["backstepping"] / rms["fixed-time"] if rms["fixed-time"] > 0 else float("inf")
                c_ratio = ratio >= C1_RATIO_MIN
                c_tv = tv["fixed-time"] < tv["finite-time"]
                part += (
                    f", bs/ft={ratio:.3g} (>= {C1_RATIO_MIN}: {c_ratio}), tv ft={_fmt(tv['fixed-time'])} "
                    f"< fin={_fmt(tv['finite-time'])} deg/s: {c_tv}"
                )
                good = good and c_ratio and c_tv
            ok = ok and good
            ev.append(part + f" -> {good}")
    return {"holds": ok, "evidence": "; ".join(ev)}


def claim_c2(s2: list[dict]) -> dict:
    ok, ev = True, []
    for u, group in sorted(_by_sign([r for r in s2 if r["controller"] == "fixed-time"]).items()):
        a = _m(group[0], "dhat_alpha_rel_rms")
        w = _m(group[0], "dhat_omega_rel_rms")
        good = a is not None and w is not None and a <= C2_REL_RMS_MAX and w <= C2_REL_RMS_MAX
        ok = ok and good
        ev.append(f"S2 fixed-time u={u:+g}: d_alpha rel rms={_fmt(a)}, d_omega rel rms={_fmt(w)} "
                  f"(<= {C2_REL_RMS_MAX}) -> {good}")
    return {"holds": ok, "evidence": "; ".join(ev)}


def claim_c3(s3: list[dict]) -> dict:
    ok, ev = True, []
    for u, group in sorted(_by_sign(s3).items()):
        settle = {r["case"]: _m(r, "settle_s") for r in group}
        if any(v is None for v in settle.values()):
            ok = False
            ev.append(f"S3 u={u:+g}: a case never settles ({ {k: _fmt(v) for k, v in settle.items()} })")
            continue
        spread = max(settle.values()) - min(settle.values())
        good = spread <= C3_SPREAD_MAX_S
        ok = ok and good
        ev.append(f"S3 u={u:+g}: settle_s {', '.join(f'{k}: {v:.3f}' for k, v in settle.items())}; "
                  f"spread {spread:.3f} s (<= {C3_SPREAD_MAX_S}) -> {good}")
    return {"holds": ok, "evidence": "; ".join(ev)}


def claim_c4(s4: list[dict], s5: list[dict]) -> dict:
    ok, ev = True, []
    for sid, runs in (("4", s4), ("5", s5)):
        for u, group in sorted(_by_sign(runs).items()):
            rms = [_m(r, "rms_err_deg") for r in group]
            mx = [_m(r, "max_abs_err_deg") for r in group]
            if any(v is None for v in rms + mx):
                ok = False
                ev.append(f"S{sid} u={u:+g}: a run was lost")
                continue
            ratio = max(rms) / min(rms) if min(rms) > 0 else float("inf")
            good = ratio <= C4_RMS_RATIO_MAX and max(mx) <= C4_MAX_ERR_DEG
            ok = ok and good
            ev.append(f"S{sid} u={u:+g}: rms worst/best {ratio:.3g} (<= {C4_RMS_RATIO_MAX}), "
                      f"max |e| {max(mx):.4g} deg (<= {C4_MAX_ERR_DEG}) -> {good}")
    return {"holds": ok, "evidence": "; ".join(ev)}


def evaluate_claims(scenarios: dict[str, list[dict]]) -> dict:
    """Claims whose scenarios were all flown; the others are left out."""
    have = set(scenarios)
    out = {}
    if {"1", "2"} <= have:
        out["C1"] = claim_c1(scenarios["1"], scenarios["2"])
    if "2" in have:
        out["C2"] = claim_c2(scenarios["2"])
    if "3" in have:
        out["C3"] = claim_c3(scenarios["3"])
    if {"4", "5"} <= have:
        out["C4"] = claim_c4(scenarios["4"], scenarios["5"])
    return out
