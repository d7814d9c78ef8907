#!/usr/bin/env python3
"""Ratio table of benches/peers.sh: reads the raw outputs of one sitting and prints
markdown tables of JAX jit against tasklevel.

  table.py RAW_DIR

RAW_DIR holds, per round k (1, 2, ...):
  jax-t1-k.out   jax_anchor.py --threads 1: lines "NAME MEDIAN us"
  jax-t2-k.out   jax_anchor.py --threads 2 (optional; only its plan line is used)
  nn-k.out       the nn bench with --peers: lines "peer NAME MEDIAN us min MIN us"
  plan-k.out     the plan bench with --peers: the same, plus threads, columns, J
With several rounds a figure is the smallest of its per-round medians (the round the
other jobs on the machine disturbed least), on both sides alike.
"""
import glob, os, re, sys

RAW = sys.argv[1]
JAX_LINE = re.compile(r"^(\w+) ([0-9.]+) us\s*$")
TL_LINE = re.compile(r"^peer (\w+) ([0-9.]+) us min ([0-9.]+) us(.*)$")


def read(pattern, rx):
    """name -> list of medians over rounds; name -> trailing text of the last round."""
    vals, extra = {}, {}
    for path in sorted(glob.glob(os.path.join(RAW, pattern))):
        with open(path) as f:
            for line in f:
                m = rx.match(line.strip())
                if m:
                    vals.setdefault(m.group(1), []).append(float(m.group(2)))
                    if rx is TL_LINE:
                        extra[m.group(1)] = m.group(4).strip()
    return vals, extra


jax1, _ = read("jax-t1-*.out", JAX_LINE)
jax2, _ = read("jax-t2-*.out", JAX_LINE)
tl, tl_extra = read("nn-*.out", TL_LINE)
tlp, tlp_extra = read("plan-*.out", TL_LINE)
tl.update(tlp); tl_extra.update(tlp_extra)
rounds = max([len(v) for v in list(jax1.values()) + list(tl.values())] or [0])


def best(d, k):
    return min(d[k]) if k in d else None


def fmt_t(us):
    if us is None:
        return "—"
    if us >= 10000:
        return f"{us / 1000:.0f} ms" if us >= 100000 else f"{us / 1000:.1f} ms"
    return f"{us:.0f} µs" if us >= 100 else f"{us:.1f} µs"


def fmt_r(jax_us, tl_us):
    if jax_us is None or tl_us is None:
        return "—"
    r = jax_us / tl_us
    x = r if r >= 1 else 1 / r
    x = f"{x:.2f}" if x < 1.1 else f"{x:.1f}"
    return f"{x}× faster" if r >= 1 else f"{x}× slower"


def table(rows):
    out = ["| figure | JAX jit | tasklevel | tasklevel vs JAX |", "|---|---|---|---|"]
    for label, j, t in rows:
        out.append(f"| {label} | {fmt_t(j)} | {fmt_t(t)} | {fmt_r(j, t)} |")
    return "\n".join(out)


J1 = lambda k: best(jax1, k)
T = lambda k: best(tl, k)
has_t2 = "plan_k16_i50_f64" in jax2 and "plan_k16_i50_f64_t2" in tl

main_rows = [
    ("train step [8,200,200,200,5], batch 10 (f64, Adam)", J1("train_b10_f64"), T("train_b10_f64")),
    ("train step, batch 64", J1("train_b64_f64"), T("train_b64_f64")),
    ("moment propagation + VJP, batch 32 ¹", J1("propvjp_b32_f64"), T("propvjp_b32_f64")),
    ("moment propagation, one input ¹", J1("prop_b1_f64"), T("prop_b1_f64")),
    ("plan, 16 starts × 50 iterations, 4 stages ²", J1("plan_k16_i50_f64"), T("plan_k16_i50_f64")),
]
if has_t2:
    main_rows.append(("plan, 2 threads ³", best(jax2, "plan_k16_i50_f64"), T("plan_k16_i50_f64_t2")))

more_rows = [
    ("moment propagation, batch 32 ¹", J1("prop_b32_f64"), T("prop_b32_f64")),
    ("moment propagation + VJP, one input ¹", J1("propvjp_b1_f64"), T("propvjp_b1_f64")),
    ("propagation + VJP, batch 32, libm erfc/exp ⁴", J1("propvjp_b32_f64"), T("propvjp_b32_f64_precise")),
    ("propagation, one input, libm erfc/exp ⁴", J1("prop_b1_f64"), T("prop_b1_f64_precise")),
    ("propagation + VJP, batch 32, StochasticNn (+ error net) ⁵", J1("propvjp_b32_f64"), T("model_propvjp_b32_f64")),
    ("propagation, one input, StochasticNn (+ error net) ⁵", J1("prop_b1_f64"), T("model_prop_b1_f64")),
    ("plan, quasi-Newton steps instead of Adam ²", J1("plan_k16_i50_f64"), T("plan_k16_i50_f64_qn")),
]

f32_rows = [
    ("moment propagation + VJP, batch 32 ¹", J1("propvjp_b32_f32"), T("propvjp_b32_f32")),
    ("moment propagation, one input ¹", J1("prop_b1_f32"), T("prop_b1_f32")),
    ("moment propagation, batch 32 ¹", J1("prop_b32_f32"), T("prop_b32_f32")),
    ("plan, 16 starts × 50 iterations, 4 stages ²", J1("plan_k16_i50_f32"), T("plan_k16_i50_f32")),
    ("plan, 2 threads ³", best(jax2, "plan_k16_i50_f32"), T("plan_k16_i50_f32_t2")),
    ("tasklevel f32 against JAX f64: propagation + VJP, batch 32", J1("propvjp_b32_f64"), T("propvjp_b32_f32")),
    ("tasklevel f32 against JAX f64: plan", J1("plan_k16_i50_f64"), T("plan_k16_i50_f32")),
]

missing = [lab for lab, j, t in main_rows if j is None or t is None]
print(table(main_rows))
if not has_t2:
    print("\n(no 2-thread plan line: " + (
        "the 2-thread JAX runs were skipped, --no-threads2 or a single CPU)" if not jax2
        else "one side's 2-thread figure is missing)"))
print("\nMore figures (the JAX column of a variant ², ⁴, ⁵ is the plain JAX figure):\n")
print(table(more_rows))
print("\nf32 ⁶ (both sides in float32 unless the row says otherwise):\n")
print(table(f32_rows))

cols = re.search(r"columns (\d+)", tl_extra.get("plan_k16_i50_f64", ""))
share = None
for path in glob.glob(os.path.join(RAW, "plan-*.out")):
    with open(path) as f:
        m = re.search(r"error net at the mean: (\d+)%", f.read())
        if m:
            share = m.group(1)
print(f"""
Wall-clock medians of single calls after warm-up calls, both sides timed the same way
(JAX: jax_anchor.py, each figure one jitted call blocked on; tasklevel: the nn and plan
benches with --peers); f64, one thread (JAX: --xla_cpu_multi_thread_eigen=false,
PJRT_NPROC=1) unless noted; {rounds} round(s){", the smallest per-round median kept" if rounds > 1 else ""}.
The machine may be shared: ratios of one sitting, not absolute speeds.

Train: the same work on both sides (one Adam step, lr 1e-3, squared error, no dropout,
weights updated in place / donated).
¹ tasklevel: the mean net alone, as JAX (Mlp::propagate, mean and diagonal variance layer
  by layer, then output_covs; + the exact VJP of sum E[y] w.r.t. the input mean through
  the mean and variance paths). Same results by different means: tasklevel keeps W∘W
  with the weights and forms the 15 distinct entries of each symmetric 5×5 output
  covariance from a cached W-by-W pair matrix, JAX squares W in every call (weights are
  call arguments) and forms the full einsum. tasklevel's erfc/exp are its default
  vectorised approximations (erfc to ~1.2e-7 relative); see ⁴.
² Not quite the same work. tasklevel runs more: every stage model is a trained
  StochasticNn whose error net also runs at the mean ({share or "?"}% of the
  matrix-product MACs of a column), and {cols.group(1) if cols else "?"} plan columns against JAX's 800
  (its initial evaluation and a final forward-only pass come on top of 16 × 50). Both
  gradients are the whole J's, through the stage means and covariances (tasklevel's
  EvalConfig::moment_gradients, the library's default; the planner process plans with
  the means-only pass by default, which is cheaper). Same step rule in the table row (tasklevel StepRule::adam, every
  iteration one batched forward + backward pass over the 16 starts); XLA hoists
  loop-invariant terms (W**2 of every layer) out of its 50-iteration loop.
³ tasklevel: each batch split over 2 threads (EvalConfig::threads = 2); JAX:
  jax_anchor.py --threads 2, XLA's default pools as wide as the CPUs it may use (2).
⁴ tasklevel with libm's erfc and std's exp (SpecialFns::Precise, ~1e-16), as accurate
  as XLA's f64 erfc (~4e-15 relative on [−8, 8]), against the same JAX figure.
⁵ What tasklevel's planner calls: StochasticNn, with input/output standardisation and
  the error net at the input mean, more work than the JAX figure.
⁶ tasklevel's prediction products in f32 (Precision::F32: weights and batch rounded to
  f32, 8-lane FMA chains, results widened; erfc/exp and the rest stay f64); JAX with
  float32 parameters and inputs throughout.""")
if missing:
    print(f"\nmissing figures: {', '.join(missing)}", file=sys.stderr)
    sys.exit(1)
