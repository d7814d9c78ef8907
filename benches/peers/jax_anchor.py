#!/usr/bin/env python3
# JAX peer of tasklevel's kernels: the same numerical work as tasklevel's train step,
# moment propagation (+ VJP) and multi-start plan, in JAX (jit, CPU, float64), run by
# benches/peers.sh. Copied below this header from the project's reference anchors, with
# one change: the propagation and plan figures run in float32 as well (the `_f32` names,
# the peers of tasklevel's f32 prediction products); torch_anchor.py, which it mentions,
# is the PyTorch version and is not included.
"""Anchor: the same numerical work as torch_anchor.py, in JAX on CPU with jax.jit,
as a Python user who wants speed would write it. Prints one line per figure
(median of repeats, microseconds), same names and format as torch_anchor.py.

  python jax_anchor.py [--threads N] [--reps R]

Figures (each one a single jitted call, blocked on with block_until_ready;
warm-up calls, the first of which compiles, are not timed):
  train_b{10,64}_{f32,f64}  one Adam step (optax.adam, lr 1e-3) of a [8,200,200,200,5]
                            ReLU MLP, MSE, via jax.value_and_grad; params and
                            optimizer state donated, as torch updates them in place
  prop_b{1,32}_{f64,f32}    mean+diag-var moment propagation through that net,
                            plus output covariance, forward only
  propvjp_b{1,32}_{f64,f32} the same plus jax.vjp of sum(E[y]) w.r.t. input mean
                            (the output covariance is still computed and returned,
                            as torch computes it in its forward pass)
  plan_k16_i50_{f64,f32}    multi-start (16) projected Adam ascent, 50 iterations
                            (lax.fori_loop), over the 4-stage pouring chain
                            (3->3, 5->5, 5->4, 4->2), expected quadratic reward at
                            the end; all starts batched; random starts drawn inside
                            the call, as torch draws them inside plan()

Weights are passed to the jitted functions as arguments (never closed over), so
XLA cannot constant-fold weight-only terms such as W**2 at compile time. Inside the
plan's 50-iteration loop XLA does hoist the loop-invariant terms out of the loop
(seen in the compiled HLO, jax 0.10.2): W**2 of every layer, the W-by-W factor of
the output-covariance einsum, and the first stage's variance product (its input
variance is zero). torch recomputes them every iteration. That is part of what jit
gives a JAX user and is left in; the 16x200 by 200x200 products, which stay in the
loop, dominate the work.

Threads: torch_anchor.py calls torch.set_num_threads(N). For --threads 1 this
script sets, before jax is imported:
  XLA_FLAGS += --xla_cpu_multi_thread_eigen=false   single-threaded Eigen dot kernels
  PJRT_NPROC=1    sizes XLA:CPU's intra-op pool and the PjRt client pool to one
                  thread (read by xla/pjrt/utils.cc DefaultThreadPoolSize); without
                  it the thunk executor still runs independent ops concurrently.
The often-quoted "intra_op_parallelism_threads=1" is not an XLA flag: with leading
dashes XLA aborts on it ("Unknown flag in XLA_FLAGS"), without them it is ignored,
so it is not set. For N > 1 the defaults are left: XLA sizes its pool to the CPUs in
the process's affinity mask (restrict with taskset if the machine has more than N).
The settings in force are printed to stderr.
"""
import argparse, functools, math, os, statistics, sys, time


def _parse_args(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--reps", type=int, default=200)
    return p.parse_args(argv)


def _configure_threads(n):
    """Must run before jax is imported."""
    if n == 1:
        flags = os.environ.get("XLA_FLAGS", "")
        if "--xla_cpu_multi_thread_eigen" not in flags:
            os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false").strip()
        os.environ["PJRT_NPROC"] = "1"


if __name__ == "__main__":
    ARGS = _parse_args()
    _configure_threads(ARGS.threads)

import jax  # noqa: E402  (after the thread settings above)
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

F32, F64 = jnp.float32, jnp.float64


def med_us(fn, reps):
    for _ in range(10): fn()          # warm-up; the first call compiles
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter(); fn(); ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e6


def mlp_init(key, din, dout, dtype, hidden=(200, 200, 200)):
    """torch.nn.Linear's default init: W, b ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    W is kept in torch's (out, in) layout."""
    dims = [din, *hidden, dout]
    params = []
    for i in range(len(dims) - 1):
        key, kw, kb = jax.random.split(key, 3)
        bound = 1.0 / math.sqrt(dims[i])
        W = jax.random.uniform(kw, (dims[i + 1], dims[i]), dtype, -bound, bound)
        b = jax.random.uniform(kb, (dims[i + 1],), dtype, -bound, bound)
        params.append((W, b))
    return key, params


def mlp_apply(params, x):
    for W, b in params[:-1]:
        x = jax.nn.relu(x @ W.T + b)
    W, b = params[-1]
    return x @ W.T + b


def mse(params, x, y):
    return jnp.mean((mlp_apply(params, x) - y) ** 2)


def make_train_step(opt):
    def step(params, opt_state, x, y):
        loss, grads = jax.value_and_grad(mse)(params, x, y)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss
    return jax.jit(step, donate_argnums=(0, 1))


SQ2 = math.sqrt(2.0); ISQ2PI = 1.0 / math.sqrt(2.0 * math.pi)


def clamp_min(x, lo):
    # torch.clamp_min's gradient is 1 where x >= lo (ties included); jnp.maximum
    # would split it 0.5/0.5 at ties, which the plan hits (zero input variance).
    return jnp.where(x >= lo, x, lo)


def relu_gauss(m, v):
    s = jnp.sqrt(clamp_min(v, 1e-12)); al = m / s
    Phi = 0.5 * jax.lax.erfc(-al / SQ2); Q = 0.5 * jax.lax.erfc(al / SQ2)
    phi = jnp.exp(-0.5 * al * al) * ISQ2PI
    mean = m * Phi + s * phi
    var = v * Phi - (s * phi) ** 2 + m * m * Phi * Q + m * s * phi * (1 - 2 * Phi)
    return mean, clamp_min(var, 0.0)


def propagate(params, mu, var):
    m, v = mu, var
    for W, b in params[:-1]:
        pm = m @ W.T + b
        pv = v @ (W ** 2).T
        m, v = relu_gauss(pm, pv)
    W, b = params[-1]
    ym = m @ W.T + b
    ycov = jnp.einsum("oi,bi,pi->bop", W, v, W)
    return ym, ycov


prop = jax.jit(propagate)


@jax.jit
def propvjp(params, mu, var):
    ym, vjp_fn, ycov = jax.vjp(lambda m: propagate(params, m, var), mu, has_aux=True)
    (g,) = vjp_fn(jnp.ones_like(ym))     # VJP of sum(E[y]) w.r.t. the input mean
    return g, ym, ycov


# Plan: chain of 4 stage models, actions at stages 0 (1-d) and 1 (2-d).
STAGES = [(2, 1, 3), (3, 2, 5), (5, 0, 4), (4, 0, 2)]
LO = jnp.array([0.0, -0.2, 0.05], F64); HI = jnp.array([1.0, 0.2, 0.3], F64)
X0 = jnp.array([0.3, 0.0], F64)


def plan_loss(acts, nets, target):
    K, dt = acts.shape[0], acts.dtype
    m = jnp.broadcast_to(X0.astype(dt), (K, 2)); v = jnp.zeros((K, 2), dt)
    for i, (net_, (dx, da, dy)) in enumerate(zip(nets, STAGES)):
        if i == 0: a_ = acts[:, 0:1]
        elif i == 1: a_ = acts[:, 1:3]
        else: a_ = None
        if a_ is not None:
            m = jnp.concatenate([m, a_], 1); v = jnp.concatenate([v, jnp.zeros_like(a_)], 1)
        m, cov = propagate(net_, m, v)
        v = jnp.diagonal(cov, axis1=1, axis2=2)
    er = -100 * ((target - m[:, 0]) ** 2 + v[:, 0]) - (m[:, 1] ** 2 + v[:, 1])
    return -er.sum()


def plan_from_u(nets, u, iters=50, target=0.5):
    """u: (K, 3) uniforms in [0, 1), the draws torch.rand makes in torch's plan()."""
    opt = optax.adam(0.02)
    lo, hi = LO.astype(u.dtype), HI.astype(u.dtype)
    acts = lo + (hi - lo) * u
    state = opt.init(acts)
    grad = jax.grad(plan_loss)

    def body(_, carry):
        acts, state = carry
        updates, state = opt.update(grad(acts, nets, target), state, acts)
        acts = optax.apply_updates(acts, updates)
        return jnp.maximum(jnp.minimum(acts, hi), lo), state

    acts, _ = jax.lax.fori_loop(0, iters, body, (acts, state))
    return acts


@functools.partial(jax.jit, static_argnames=("K", "dtype"))
def plan(nets, key, K=16, dtype=F64):
    key, sub = jax.random.split(key)
    return plan_from_u(nets, jax.random.uniform(sub, (K, 3), dtype)), key


def main(a):
    print(f"# jax {jax.__version__} on {jax.devices()[0].platform}, --threads {a.threads}: "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r} "
          f"PJRT_NPROC={os.environ.get('PJRT_NPROC', '(unset)')}, "
          f"{len(os.sched_getaffinity(0))} cpus in affinity mask", file=sys.stderr)
    if a.threads > 1 and a.threads != len(os.sched_getaffinity(0)):
        print(f"# note: --threads {a.threads} leaves XLA's defaults, whose pool is as wide as "
              f"the affinity mask; run under taskset -c to use {a.threads} cpus", file=sys.stderr)
    key = jax.random.PRNGKey(0)
    bur = jax.block_until_ready

    for dtype, tag in ((F32, "f32"), (F64, "f64")):
        key, params = mlp_init(key, 8, 5, dtype)
        opt = optax.adam(1e-3)
        st = {"p": params, "s": opt.init(params)}
        step = make_train_step(opt)
        for b in (10, 64):
            key, kx, ky = jax.random.split(key, 3)
            x = jax.random.normal(kx, (b, 8), dtype); y = jax.random.normal(ky, (b, 5), dtype)
            def run():
                p, s, loss = bur(step(st["p"], st["s"], x, y))
                st["p"], st["s"] = p, s
            print(f"train_b{b}_{tag} {med_us(run, a.reps):.1f} us", flush=True)

    for dtype, tag in ((F64, "f64"), (F32, "f32")):
        key, net = mlp_init(key, 8, 5, dtype)
        for b in (1, 32):
            key, km, kv = jax.random.split(key, 3)
            mu = jax.random.normal(km, (b, 8), dtype)
            var = jax.random.uniform(kv, (b, 8), dtype) * 0.01
            print(f"prop_b{b}_{tag} {med_us(lambda: bur(prop(net, mu, var)), a.reps):.1f} us",
                  flush=True)
            print(f"propvjp_b{b}_{tag} {med_us(lambda: bur(propvjp(net, mu, var)), a.reps):.1f} us",
                  flush=True)

    for dtype, tag in ((F64, "f64"), (F32, "f32")):
        nets = []
        for dx, da, dy in STAGES:
            key, p_ = mlp_init(key, dx + da, dy, dtype); nets.append(p_)
        pk = {"k": key}
        def run_plan():
            acts, pk["k"] = bur(plan(nets, pk["k"], dtype=dtype))
        print(f"plan_k16_i50_{tag} {med_us(run_plan, max(5, a.reps // 20)):.1f} us", flush=True)


if __name__ == "__main__":
    main(ARGS)
