"""Gain tuning: gradients (Gauss-Newton with the forward-mode Jacobian; Adam) against the
gradient-free baseline CMA-ES (pycma) on the same cost, coordinates and start.

The cost is ``fivebar tune``'s: the paper's circle at periods 3, 4, 5, 6 s over 3 s each, the
virtual robot as plant and model (friction and armature fed forward), 1 kHz, quantised
encoder, velocity from encoder differences; start: the paper's hardware gains.

Counts: one forward evaluation of the cost (all B rollouts) is one rollout-equivalent; a
gradient (Adam) or a Jacobian (Gauss-Newton) evaluation counts at its measured time relative
to a forward evaluation (median of repeats, after compilation). CMA-ES evaluates each
generation in one vmapped call; each candidate counts as one forward evaluation.

The encoder quantisation makes the cost rough at small scales (a few % between gains that
differ by 1e-6); the cost therefore averages over ``--encoder-phases`` sub-count offsets of the
encoder grid (default 4; roughness down about 2x). Every method's best-so-far gains are also
scored on a held-out cost
(periods 3 to 6 s in 0.5 s steps, 7 s each) so that "reaching the CMA-ES result" does not
hinge on which method was luckier with the rounding: the best of 1500 CMA-ES evaluations of
the training cost is partly the luckiest rounding, not better gains. Both comparisons are
printed: against CMA-ES's training cost and against its held-out cost.

    python benchmarks/bench_tuning.py [--cma-evals 1500] [--gn-steps 15] [--adam-steps 60]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fivebar_jax.control import ctc as ctl  # noqa: E402
from fivebar_jax.control import stability as st  # noqa: E402
from fivebar_jax.studies import tuning as tu  # noqa: E402
from fivebar_jax.model.params import FiveBarParams  # noqa: E402


def median_time(fn, repeats=5):
    jax.block_until_ready(fn())  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def best_so_far(history):
    """Per evaluation: (index of the best stable evaluation so far, its loss)."""
    best_i, best, out = None, np.inf, []
    for i, h in enumerate(history):
        if h["stable"] and h["loss"] < best:
            best_i, best = i, h["loss"]
        out.append((best_i, best))
    return out


def cost_to_reach(history, target, rollout_eq):
    """First evaluation whose best-so-far loss <= target: its index, rollout-equivalents and
    wall time; None if never."""
    for i, (_, best) in enumerate(best_so_far(history)):
        if best <= target:
            h = history[i]
            return {"evaluation": i, "rollout_equivalents": rollout_eq(h),
                    "wall_s": h["wall_s"], "loss": best}
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cma-evals", type=int, default=1500)
    ap.add_argument("--cma-sigma", type=float, nargs="+", default=[1.0, 2.0])
    ap.add_argument("--gn-steps", type=int, default=15)
    ap.add_argument("--adam-steps", type=int, default=60)
    ap.add_argument("--periods", type=float, nargs="+", default=[3.0, 4.0, 5.0, 6.0])
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--encoder-phases", type=int, default=4,
                    help="sub-count offsets of the encoder grid the cost averages over "
                         "(``tuning.encoder_phases``; 1: one phase, the roughest cost)")
    ap.add_argument("--out", default="benchmarks/results/tuning.json")
    args = ap.parse_args()

    p = FiveBarParams.virtual_robot()
    q, k_phases = p.actuators.encoder_resolution, args.encoder_phases
    train = tu.encoder_phases(tu.paper_circles(p, args.periods, args.duration), q, k_phases)
    problem = tu.make_problem(p, p, train)
    val_problem = tu.make_problem(p, p, tu.encoder_phases(
        tu.paper_circles(p, np.arange(3.0, 6.01, 0.5), 7.0), q, k_phases))
    region = tu._region(problem, None, st.DEFAULT_MIN_DECAY_RATE)
    u0 = jnp.asarray(region.gain_map.from_gains(ctl.Gains.paper_hardware()))
    k, w = region.kernels(problem), problem.weights

    # measured costs (after compilation) relative to one forward evaluation
    popsize = 4 + int(3 * np.log(6))  # pycma's default for 6 parameters
    t_fwd = median_time(lambda: k.residuals(u0, w))
    t_val = median_time(lambda: k.values(u0[None], w))
    t_grad = median_time(lambda: k.value_and_grad(u0, w))
    t_jac = median_time(lambda: k.jacobian(u0, w))
    t_pop = median_time(lambda: k.values(jnp.tile(u0, (popsize, 1)), w))
    t_forward = min(t_fwd, t_val)
    r_grad, r_jac = t_grad / t_forward, t_jac / t_forward
    print(f"forward {t_forward * 1e3:.1f} ms, gradient {t_grad * 1e3:.1f} ms ({r_grad:.2f}x), "
          f"Jacobian {t_jac * 1e3:.1f} ms ({r_jac:.2f}x), CMA population of {popsize} "
          f"{t_pop * 1e3:.1f} ms ({t_pop / t_forward / popsize:.2f}x per candidate)")

    runs = {}
    for sigma in args.cma_sigma:
        _, rep = tu.tune_gains_cmaes(problem, sigma0=sigma, max_evaluations=args.cma_evals,
                                     show_progress=True)
        runs[f"cma-es sigma0={sigma:g}"] = rep
    _, runs["gauss-newton"] = tu.tune_gains(p, p, problem=problem, optimizer="gauss-newton",
                                            steps=args.gn_steps)
    _, runs["adam"] = tu.tune_gains(p, p, problem=problem, optimizer="adam",
                                    steps=args.adam_steps, learning_rate=0.2)

    ratios = {name: (r_jac if name == "gauss-newton" else r_grad) for name in runs}

    def rollout_eq(name, h):
        return h["forward_evaluations"] + ratios[name] * h["gradient_evaluations"]

    results = {}
    for name, rep in runs.items():
        hist = rep["history"]
        b = best_so_far(hist)
        # held-out score of the best-so-far gains at ~12 checkpoints along the run
        marks = sorted({int(round(x)) for x in np.linspace(0, len(hist) - 1, 12)})
        us = np.stack([region.gain_map.from_gains(ctl.Gains.from_dict(hist[b[i][0]]["gains"]))
                       for i in marks])
        v = np.asarray(region.kernels(val_problem).values(jnp.asarray(us),
                                                          val_problem.weights))
        results[name] = {
            "train_loss": rep["loss"],
            "heldout_loss": float(v[-1]),
            "evaluations": len(hist),
            "forward_evaluations": hist[-1]["forward_evaluations"],
            "gradient_evaluations": hist[-1]["gradient_evaluations"],
            "rollout_equivalents": rollout_eq(name, hist[-1]),
            "wall_s": rep["wall_s"],
            "gains": hist[b[-1][0]]["gains"],
            "checkpoints": [{"evaluation": i, "rollout_equivalents": rollout_eq(name, hist[i]),
                             "wall_s": hist[i]["wall_s"], "train_best": b[i][1],
                             "heldout": float(vi)} for i, vi in zip(marks, v)],
            "loss_history": [h["loss"] for h in hist],
        }

    cma_name = min((n for n in results if n.startswith("cma")),
                   key=lambda n: results[n]["heldout_loss"])
    cma = results[cma_name]
    comparison = {"cma_reference": cma_name}
    for name in ("gauss-newton", "adam"):
        train_hit = cost_to_reach(runs[name]["history"], 1.01 * cma["train_loss"],
                                  lambda h, n=name: rollout_eq(n, h))
        held_hit = next((c for c in results[name]["checkpoints"]
                         if c["heldout"] <= 1.01 * cma["heldout_loss"]), None)
        comparison[name] = {"reaches_cma_train_cost_within_1pct": train_hit,
                            "reaches_cma_heldout_cost_within_1pct": held_hit}
        for key, hit in (("train", train_hit), ("heldout", held_hit)):
            if hit:
                comparison[name][f"{key}_rollout_ratio"] = (cma["rollout_equivalents"]
                                                            / hit["rollout_equivalents"])
                comparison[name][f"{key}_wall_ratio"] = cma["wall_s"] / max(hit["wall_s"],
                                                                            1e-9)
    out = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "device": str(jax.devices()[0]), "jax": jax.__version__},
        "problem": {"periods_s": args.periods, "duration_s": args.duration, "rate_hz": 1000.0,
                    "encoder_phases": k_phases,
                    "plant": "virtual_robot", "model": "virtual_robot", "quantize": True,
                    "start": "paper hardware gains", "heldout_periods_s": np.arange(
                        3.0, 6.01, 0.5).tolist(), "heldout_duration_s": 7.0},
        "cost_ratios": {"forward_s": t_forward, "gradient_s": t_grad, "jacobian_s": t_jac,
                        "gradient_over_forward": r_grad, "jacobian_over_forward": r_jac,
                        "cma_population_s": t_pop, "popsize": popsize},
        "runs": results, "comparison": comparison,
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"\n{'method':<22}{'train':>10}{'held-out':>10}{'evals':>7}{'rollout-eq':>12}"
          f"{'wall s':>9}")
    for name, r in results.items():
        print(f"{name:<22}{r['train_loss']:>10.4g}{r['heldout_loss']:>10.4g}"
              f"{r['evaluations']:>7d}{r['rollout_equivalents']:>12.1f}{r['wall_s']:>9.1f}")
    for name in ("gauss-newton", "adam"):
        c = comparison[name]
        for key in ("train", "heldout"):
            hit = c[f"reaches_cma_{key}_cost_within_1pct"]
            if hit:
                print(f"{name}: within 1 % of {cma_name}'s {key} cost after "
                      f"{hit['rollout_equivalents']:.1f} rollout-eq / {hit['wall_s']:.1f} s: "
                      f"{c[f'{key}_rollout_ratio']:.1f}x fewer rollout-eq, "
                      f"{c[f'{key}_wall_ratio']:.1f}x less wall time")
            else:
                print(f"{name}: never within 1 % of {cma_name}'s {key} cost")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
