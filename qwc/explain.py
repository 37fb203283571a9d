"""`qwc explain DIR [FQN | --group G | --step S]`: the chain of decisions behind a Linear (or a group, or a denoising
step) and their evidence, in plain words. Every figure is read from the artifact's plan.json; nothing is recomputed,
and a decision a pass did not make (e.g. no saliency in the recipe) is said to be absent, never guessed.
"""
from __future__ import annotations

import difflib

from .errors import QwcError
from .plan import QuantPlan

WHY_ADMISSIBLE = {
    "same_linear": "its contexts are the modes of one physical Linear, so they read the same input columns",
    "shared_value_pathway": "its Linears read one coordinate system the arch plugin declares (value_pathways: "
                            "the same input basis, no non-coordinate-preserving op between them)",
    "same_role_across_depth": "one role of one stream at every depth, pooled under the explicit exchangeable_depth "
                              "assumption",
    "single": "a single context: nothing is pooled",
}


def _g(x) -> str:
    return f"{x:.4g}" if isinstance(x, float) else str(x)


def _unknown(what: str, name: str, known) -> QwcError:
    near = difflib.get_close_matches(name, list(known), n=5, cutoff=0.5)
    hint = f"; close matches: {', '.join(near)}" if near else f"; {len(list(known))} known"
    return QwcError(f"unknown {what} {name!r} in this plan{hint}")


def _outlier_group_lines(ev: dict) -> list[str]:
    out = [f"    screen: {ev.get('decision', 'no decision recorded')}"]
    if "n_star" in ev:
        n_cal, n_star = ev.get("n_cal"), ev["n_star"]
        out.append(f"    N* = {_g(n_star)} against N_cal = {n_cal}: "
                   + ("pooling wins at this calibration size (N_cal < N*)" if n_cal < n_star else
                      "per-context masks win at this calibration size (N_cal >= N*)")
                   + (f"; effective sample size {_g(ev['n_eff'])}" if "n_eff" in ev else ""))
    st = ev.get("stability")
    if st:
        out.append(f"    bootstrap mask stability (IoU): pooled {_g(st.get('pooled'))}, per-context "
                   f"{_g(st.get('per_context'))}")
    cur = ev.get("curves")
    if cur and cur.get("N"):
        i = len(cur["N"]) - 1
        out.append(f"    recovered Top-K energy at N = {cur['N'][i]}: pooled "
                   f"{_g(cur['recovered_topk_energy_pooled'][i])}, per-context "
                   f"{_g(cur['recovered_topk_energy_per_context'][i])}; risk ratio measured "
                   f"{_g(cur['risk_ratio_measured'][i])} vs predicted {_g(cur['risk_ratio_predicted'][i])}")
    if "override" in ev:
        out.append(f"    override: {ev['override']}")
    if "exposure" in ev:
        out.append(f"    exposure of the members (calls per policy step, normalised): {ev['exposure']}")
    return out


def explain_layer(plan: QuantPlan, fqn: str) -> str:
    if fqn not in plan.layers:
        if fqn in plan.bypass:
            return f"{fqn}: not a candidate Linear of arch {plan.arch!r}; it stays in full precision (bypass)"
        raise _unknown("Linear", fqn, plan.layers)
    lp = plan.layers[fqn]
    ev = lp.evidence
    out = [f"{fqn}: stream {lp.stream}, modes {', '.join(lp.modes)}, {lp.in_features} -> {lp.out_features}",
           f"  format: weights {lp.w_format} ({lp.weight_method}), activations {lp.a_format}"
           + (f", {lp.a_format_protected} at the protected steps of its stream" if lp.a_format_protected else "")
           + (f"; {lp.w_hi_share:.2%} of the weights at {lp.w_hi_format}" if lp.w_hi_format else "")]
    g = plan.groups.get(lp.group)
    if g is not None:
        out.append(f"  group {g.id!r} ({g.coupling}, {len(g.members)} context{'s' if len(g.members) > 1 else ''}, "
                   f"dim {g.dim}{', exchangeable depth' if g.exchangeable_depth else ''}): admissible because "
                   f"{WHY_ADMISSIBLE.get(g.coupling, 'of its declared coupling')}")
    if lp.rotation != "none" or lp.smoothing:
        rot, sm = ev.get("rotation", {}), ev.get("smoothing", {})
        parts = []
        if lp.rotation != "none":
            parts.append(f"rotation {lp.rotation}" + (f" (block {rot['block']})" if "block" in rot else ""))
        if lp.smoothing:
            parts.append("smoothing" + (f" alpha {_g(sm['alpha'])}, scales in [{_g(sm['s_min'])}, "
                                        f"{_g(sm['s_max'])}]" if "alpha" in sm else ""))
        out.append("  transforms: " + ", ".join(parts))
    oe = ev.get("outliers")
    if oe is not None:
        chans = oe.get("channels", [])
        out.append(f"  outliers: {lp.outlier_channels} input channel{'s' if lp.outlier_channels != 1 else ''} on "
                   f"the BF16 path {chans}" + (f" (the {oe['primary_copy']} copy's mask)" if "primary_copy" in oe
                                               else ""))
        gev = (g.evidence.get("outliers") if g is not None else None) or {}
        if gev:
            out.append(f"    mask {'pooled over' if g.pooled else 'chosen per context in'} group {g.id!r}:")
            out += _outlier_group_lines(gev)
    else:
        out.append("  outliers: none chosen (the recipe has no outliers pass)")
    se = ev.get("saliency")
    if se is not None:
        out.append(f"  saliency ({se.get('source')} source, {se.get('trajectories')} trajectories): tr G = "
                   f"{_g(se.get('fisher_trace'))}, tr Sigma = {_g(se.get('sigma_trace'))}, unit-error sensitivity "
                   f"{_g(se.get('sensitivity'))}" + (f", cross-objective term {_g(se['cross_term'])}"
                                                       if "cross_term" in se else ""))
    ae = ev.get("allocation")
    if ae is not None:
        n = (plan.descriptors.get("bit_allocation") or {}).get("candidates")
        why = (f"selected: among the top {ae.get('capacity')} by benefit (budget {_g(ae.get('budget'))}), so it runs "
               f"at {ae.get('hi')}" if ae.get("selected") else
               f"not selected: outside the top {ae.get('capacity')} by benefit (budget {_g(ae.get('budget'))}), so "
               f"it stays at {ae.get('lo')}")
        out.append(f"  bit allocation: rank {ae.get('rank')}{f' of {n}' if n else ''} by benefit "
                   f"{_g(ae.get('benefit'))} (D at {ae.get('lo')} {_g(ae.get('D_lo'))}, at {ae.get('hi')} "
                   f"{_g(ae.get('D_hi'))}); {why}"
                   + (f"; selected in {ae['bootstrap_selection_frequency']:.0%} of the bootstrap resamples"
                      if isinstance(ae.get("bootstrap_selection_frequency"), (int, float)) else ""))
    elif se is None:
        out.append(f"  saliency: none (the recipe assigns formats without it): {lp.w_format} / {lp.a_format}")
    ge = ev.get("gptq")
    if ge is not None:
        out.append(f"  GPTQ ({ge.get('format')}, order {ge.get('order')}): proxy loss {_g(ge.get('proxy_loss_gptq'))}"
                   f" against RTN {_g(ge.get('proxy_loss_rtn'))} (ratio {_g(ge.get('proxy_ratio'))})"
                   + (f", damping raised {ge['damp_escalations']} times" if ge.get("damp_escalations") else ""))
    elif lp.weight_method != "gptq":
        out.append(f"  weights: {lp.weight_method} (no GPTQ in the recipe)")
    sc = plan.schedules.get(lp.stream)
    if sc is not None:
        out.append("  step schedule of its stream:")
        out += ["    " + line for line in _schedule_lines(sc)]
    return "\n".join(out)


def _schedule_lines(sc) -> list[str]:
    ev = sc.evidence or {}
    out = [f"stream {sc.stream}: {sc.steps} steps, protected {sc.protected_steps or 'none'}"
           + (f" at {sc.protected_format}" if sc.protected_format else "") + f" (chosen by: {sc.method})"]
    for key, what in (("S_syn", "synthetic profile"), ("S_obs", "observational profile"),
                      ("S_replay", "replay profile")):
        prof = ev.get(key)
        if prof:
            order = sorted(range(len(prof)), key=lambda t: (-prof[t], t))
            out.append(f"{what} {key} by step: " + ", ".join(f"{t}: {_g(v)}" for t, v in enumerate(prof))
                       + f"; largest at step {order[0]}")
    for key in ("incumbent", "targets"):
        if key in ev:
            out.append(f"{key}: {ev[key]}")
    return out


def explain_group(plan: QuantPlan, gid: str) -> str:
    if gid not in plan.groups:
        raise _unknown("group", gid, plan.groups)
    g = plan.groups[gid]
    out = [f"group {g.id!r}: {g.coupling}, dim {g.dim}{', exchangeable depth' if g.exchangeable_depth else ''}",
           f"  admissible because {WHY_ADMISSIBLE.get(g.coupling, 'of its declared coupling')}",
           f"  {len(g.members)} contexts:"]
    for fqn, mode in g.members:
        lp = plan.layers.get(fqn)
        fmt = f"{lp.w_format}/{lp.a_format}, {lp.outlier_channels} outlier channels" if lp else "?"
        out.append(f"    {fqn} in {mode}: {fmt}")
    gev = g.evidence.get("outliers")
    if gev:
        out.append(f"  outlier masks: {'pooled' if g.pooled else 'per context'}")
        out += ["  " + line for line in _outlier_group_lines(gev)]
        for key, chans in sorted(gev.get("context_masks", {}).items()):
            out.append(f"    mask of {key.replace('|', ' in ')}: {chans}")
    else:
        out.append("  outlier masks: none (the recipe has no outliers pass)")
    return "\n".join(out)


def explain_step(plan: QuantPlan, step: int) -> str:
    rows = [s for s in plan.schedules.values() if 0 <= step < s.steps]
    if not rows:
        raise QwcError(f"no stream of this plan has a step {step} (streams: "
                       + ", ".join(f"{s.stream} 0..{s.steps - 1}" for s in plan.schedules.values()) + ")")
    out = []
    for sc in rows:
        protected = step in sc.protected_steps
        switch = [lp.fqn for lp in plan.layers.values() if lp.a_format_protected]
        out.append(f"step {step} of stream {sc.stream!r}: "
                   + (f"protected: the {len(switch)} Linears with a protected format run {sc.protected_format} "
                      f"activations when called in this stream's step {step}" if protected else
                      "not protected: every Linear runs its planned format"))
        prof = (sc.evidence or {}).get("S_replay") or (sc.evidence or {}).get("S_syn")
        if prof:
            order = sorted(range(len(prof)), key=lambda t: (-prof[t], t))
            out.append(f"  its profile value {_g(prof[step])} ranks {order.index(step) + 1} of {len(prof)} steps")
        out += ["  " + line for line in _schedule_lines(sc)]
    return "\n".join(out)


def explain_plan(plan: QuantPlan) -> str:
    from collections import Counter
    fmts = Counter((lp.w_format, lp.a_format) for lp in plan.layers.values())
    pooled = sum(1 for g in plan.groups.values() if g.pooled)
    out = [f"{plan.arch}/{plan.config} recipe {plan.recipe}: {len(plan.layers)} Linears, {len(plan.groups)} groups "
           f"({pooled} with pooled outlier masks)", "  pipeline: " + ", ".join(plan.pipeline),
           "  formats (weights/activations): " + ", ".join(f"{w}/{a}: {n}" for (w, a), n in sorted(fmts.items()))]
    for sc in plan.schedules.values():
        out += ["  " + line for line in _schedule_lines(sc)]
    out.append("  explain one: qwc explain DIR FQN | --group G | --step S")
    return "\n".join(out)


def explain(path, fqn: str | None = None, group: str | None = None, step: int | None = None) -> str:
    from .artifact import read_artifact
    plan = read_artifact(path).plan
    if sum(x is not None for x in (fqn, group, step)) > 1:
        raise QwcError("qwc explain: give one of FQN, --group or --step")
    if fqn is not None:
        return explain_layer(plan, fqn)
    if group is not None:
        return explain_group(plan, group)
    if step is not None:
        return explain_step(plan, step)
    return explain_plan(plan)
