"""The kernel bodies and how they run: the forward kernel (summary rows, and with ``save`` every
tick's record), the reverse kernel (the ticks backwards, each recomputed from its record and
differentiated with ``jax.vjp``), run as one Pallas program per block of robots or as a plain
XLA loop (``IMPLEMENTATIONS``), tied together by a custom VJP (``summary_rows``)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from fivebar_jax.sim.fused.record import (
    carry_rows,
    n_carry,
    n_record,
    record_rows,
    restored,
)
from fivebar_jax.sim.fused.tick import (
    COUNT_ROWS,
    Statics,
    closed_loop,
    reference_at,
    slot_values,
)

IMPLEMENTATIONS = ("xla", "pallas", "pallas-interpret")


# lax.fori_loop with an int32 counter, written out as a scan: fori_loop's counter is int64
# under jax_enable_x64, and 64-bit index arithmetic is slow on GPUs.
def loop(body, carry, length, packed=False):
    """body(t, carry) -> (carry, y) for t = 0 .. length - 1; returns the last carry and the
    y's stacked on a leading (length,) axis (None when y is None). packed: the carry's (BLOCK,)
    rows travel through the loop as one (rows, BLOCK) array. XLA's CPU loop copies every
    carried row that it cannot prove it may overwrite in place: in the reverse pass that was
    most of them, every tick; one array built at the end of the body it overwrites in place.
    (Not for the forward pass: packed, it took three times as long on the CPU.)"""
    leaves, treedef = jax.tree_util.tree_flatten(carry)
    is_row = [packed and jnp.ndim(x) == 1 for x in leaves]

    def pack(inner):
        xs = treedef.flatten_up_to(inner)
        rows = [x for x, r in zip(xs, is_row) if r]
        return (jnp.stack(rows) if rows else None), [x for x, r in zip(xs, is_row) if not r]

    def unpack(c):
        rows, rest = c
        rows, rest = iter([] if rows is None else list(rows)), iter(rest)
        return treedef.unflatten([next(rows) if r else next(rest) for r in is_row])

    def counted(c, _):
        t, inner = c
        inner, y = body(t, unpack(inner))
        return (t + 1, pack(inner)), y

    (_, carry), ys = jax.lax.scan(counted, (np.int32(0), pack(carry)), None, length=length)
    return unpack(carry), ys


def split_refs(refs, has_shared, has_rows):
    refs = list(refs)
    shared_ref = refs.pop(0) if has_shared else None
    rows_ref = refs.pop(0) if has_rows else None
    return shared_ref, rows_ref, refs


def forward_kernel(*refs, s: Statics, has_shared, has_rows, save):
    """Summary rows (len(s.rows), BLOCK); with save, also every tick's ``record_rows``
    (T, K, BLOCK), K = ``n_record(s)``, for the reverse pass (stored tick by tick into a Pallas
    ref; as the loop's stacked outputs when the body runs as XLA: one (K, B) block per tick, so
    XLA writes a single slice per tick, not K of them)."""
    shared_ref, rows_ref, (ref_ref, out_ref, *rest) = split_refs(refs, has_shared, has_rows)
    records_ref = rest[0] if save else None
    in_loop = save and not isinstance(records_ref, Sink)
    carry0, tick = closed_loop(slot_values(s, shared_ref, rows_ref), s)

    def body(t, carry):
        new, tick_record = tick(reference_at(ref_ref, t), carry)
        if not save:
            return new, None
        rows = record_rows(s, new, tick_record)
        if not in_loop:
            return new, jnp.stack(rows)
        for k, row in enumerate(rows):
            records_ref[t, k, :] = row
        return new, None

    (_, _, acc), ys = loop(body, carry0, s.ticks)
    if ys is not None:
        records_ref[...] = ys
    for k, name in enumerate(s.rows):
        out_ref[k, :] = acc[name]


def live_rows(carry, live):
    """The carry with only the ``live`` summary rows."""
    state, cs, acc = carry
    return state, cs, {name: acc[name] for name in live}


def backward_kernel(*refs, s: Statics, has_shared, has_rows, perturbed, live, prefetch):
    """Reverse pass: from the stored records (T, K, BLOCK) (``record_rows``) and the cotangents of
    the ``live`` summary rows (len(live), BLOCK), the cotangent of each ``perturbed`` input,
    (kind, index) of a shared or row slot, per robot: (len(perturbed), BLOCK). Each tick is
    recomputed from its stored record and differentiated by ``jax.vjp`` (element-wise on
    (BLOCK,) rows: shared scalars are differentiated as rows, so no reductions run inside the
    loop). A summary row feeds only itself (and the underivable ``failed``), so rows whose
    cotangent is zero and the counts (``COUNT_ROWS``) are left out of the differentiated tick,
    and with them what computes only them (e.g. the singularity measures when the loss has no
    min_type). With prefetch (the Pallas kernel) each tick's loads are issued one tick ahead,
    so their latency overlaps the arithmetic; without (the body as an XLA loop, whose CPU
    backend would copy the prefetched rows every tick) the loop's carry is ``loop``'s packed
    one."""
    shared_ref, rows_ref, (ref_ref, records_ref, ct_ref, grad_ref) = split_refs(
        refs, has_shared, has_rows)
    base = slot_values(s, shared_ref, rows_ref)
    slot_leaves, slot_def = jax.tree_util.tree_flatten(s.slots)
    base_leaves = slot_def.flatten_up_to(base)
    primals = [s.lanes(shared_ref[i]) if kind == "shared" else rows_ref[i, :]
               for kind, i in perturbed]

    def perturbed_loop(pv):
        chosen = dict(zip(perturbed, pv))
        leaves = [chosen.get((slot.kind, slot.index), x)
                  for slot, x in zip(slot_leaves, base_leaves)]
        return closed_loop(jax.tree_util.tree_unflatten(slot_def, leaves), s)

    carry0, _ = perturbed_loop(primals)
    state0, cs0, _ = carry0
    zeros = functools.partial(jax.tree_util.tree_map, jnp.zeros_like)
    ct_final = (zeros(state0), zeros(cs0), {name: ct_ref[k, :] for k, name in enumerate(live)})

    initial_rows = carry_rows(s, carry0)
    carried = n_carry(s)

    def stored_at(t):
        """Tick t's ``restored`` rows (its incoming carry's from record t - 1, or for t = 0 of
        the initial carry, the rest from record t) and its reference."""
        incoming = [jnp.where(t > 0, records_ref[jnp.maximum(t - 1, 0), k, :], row0)
                    for k, row0 in enumerate(initial_rows)]
        rest = [records_ref[t, k, :] for k in range(carried, n_record(s))]
        return incoming + rest, reference_at(ref_ref, t)

    def body(i, carry):
        ct, grad, stored = carry
        t = np.int32(s.ticks - 1) - i
        if prefetch:  # the next (earlier) tick's loads, issued before this tick's arithmetic
            rows, reference_t = stored
            stored = stored_at(jnp.maximum(t - 1, 0))
        else:
            rows, reference_t = stored_at(t)
        (state, cs, acc), given = restored(s, rows, carry0)

        def live_tick(state, cs, live_acc, pv):
            carry = (state, cs, {**acc, **live_acc})
            return live_rows(perturbed_loop(pv)[1](reference_t, carry, given)[0], live)

        _, vjp = jax.vjp(live_tick, *live_rows((state, cs, acc), live), primals)
        *ct, d = vjp(tuple(ct))
        return (tuple(ct), [a + b for a, b in zip(grad, d)], stored), None

    init = (ct_final, [jnp.zeros_like(p) for p in primals],
            stored_at(np.int32(s.ticks - 1)) if prefetch else None)
    (ct0, grad, _), _ = loop(body, init, s.ticks, packed=not prefetch)
    _, vjp0 = jax.vjp(lambda pv: live_rows(perturbed_loop(pv)[0], live), primals)
    (d,) = vjp0(ct0)
    for k, (a, b) in enumerate(zip(grad, d)):
        grad_ref[k, :] = a + b


class Sink:
    """Stands in for an output ref when a kernel body runs as plain XLA: ``sink[k, :] = row``
    sets row k, ``sink[...] = array`` the whole output."""

    def __init__(self):
        self.rows, self.whole = {}, None

    def __setitem__(self, index, value):
        if index is Ellipsis:
            self.whole = value
        else:
            self.rows[index[0]] = value

    def array(self):
        if self.whole is not None:
            return self.whole
        return jnp.stack([self.rows[k] for k in range(len(self.rows))])


@dataclasses.dataclass(frozen=True)
class Program:
    """How the kernels run (``implementation``) on n robots padded to n_pad (whole blocks)."""

    s: Statics
    implementation: str
    n: int
    n_pad: int
    n_shared: int
    n_rows: int
    num_warps: int

    def _inputs(self, shared, rows, ref6):
        inputs, specs = [], []
        if self.n_shared:
            inputs.append(jnp.stack(shared))
            specs.append(pl.BlockSpec((self.n_shared,), lambda i: (0,)))
        if self.n_rows:
            inputs.append(jnp.pad(jnp.stack(rows), ((0, 0), (0, self.n_pad - self.n)),
                                  mode="edge"))
            specs.append(self._spec((self.n_rows,)))
        inputs.append(ref6)
        specs.append(pl.BlockSpec((self.s.ticks, 6), lambda i: (0, 0)))
        return inputs, specs

    def _spec(self, lead):
        """Block of one program in an array (*lead, n_pad): (*lead, BLOCK)."""
        zeros = (0,) * len(lead)
        return pl.BlockSpec((*lead, self.s.block), lambda i: (*zeros, i))

    def _run(self, kernel, inputs, in_specs, out_leads):
        kernel = functools.partial(kernel, s=self.s, has_shared=bool(self.n_shared),
                                   has_rows=bool(self.n_rows))
        if self.implementation == "xla":  # the arrays themselves stand in for the refs
            sinks = [Sink() for _ in out_leads]
            kernel(*inputs, *sinks)
            return [x.array() for x in sinks]
        compiler_params = None
        if self.implementation == "pallas":
            from jax.experimental.pallas import triton as plgpu

            compiler_params = plgpu.CompilerParams(num_warps=self.num_warps, num_stages=1)
        return pl.pallas_call(
            kernel,
            out_shape=[jax.ShapeDtypeStruct((*lead, self.n_pad), self.s.dtype)
                       for lead in out_leads],
            grid=(self.n_pad // self.s.block,),
            in_specs=in_specs,
            out_specs=[self._spec(lead) for lead in out_leads],
            compiler_params=compiler_params,
            interpret=self.implementation == "pallas-interpret",
            name="fused_summary_rollout",
        )(*inputs)

    def forward(self, shared, rows, ref6, save=False):
        """[summary rows (len(s.rows), n_pad)] and with save the stored records
        (T, n_record(s), n_pad)."""
        inputs, specs = self._inputs(shared, rows, ref6)
        leads = [(len(self.s.rows),)] + ([(self.s.ticks, n_record(self.s))] if save else [])
        return self._run(functools.partial(forward_kernel, save=save), inputs, specs, leads)

    def backward(self, shared, rows, ref6, records, ct_live, live, perturbed):
        """Per-robot cotangents (len(perturbed), n) of the perturbed slots from the cotangents
        ct_live (len(live), n) of the summary rows named ``live`` (the others' are zero)."""
        inputs, specs = self._inputs(shared, rows, ref6)
        inputs += [records, jnp.pad(ct_live, ((0, 0), (0, self.n_pad - self.n)))]
        specs += [self._spec((self.s.ticks, n_record(self.s))), self._spec((len(live),))]
        kernel = functools.partial(backward_kernel, perturbed=tuple(perturbed),
                                   live=tuple(live), prefetch=self.implementation != "xla")
        (grad,) = self._run(kernel, inputs, specs, [(len(perturbed),)])
        return grad[:, :self.n]


def summary_rows(program: Program, shared, rows, ref6):
    """The summary rows of the closed loop, a tuple of (n,) arrays in ``Statics.rows``' order,
    with a reverse-mode rule: the forward pass also stores every tick's record, the reverse pass
    (``backward_kernel``) runs the ticks backwards, recomputing each from its record. Symbolic
    zeros tell which inputs are differentiated (only their cotangents are computed) and which
    rows the loss uses (only those are differentiated)."""
    n = program.n

    def split(out):
        return tuple(out[k, :n] for k in range(len(program.s.rows)))

    @jax.custom_vjp
    def run(shared, rows, ref6):
        return split(program.forward(shared, rows, ref6)[0])

    def fwd(shared, rows, ref6):
        if ref6.perturbed:
            raise ValueError("fused_summary_rollout is not differentiable with respect to the "
                             "reference trajectory (differentiate rollout.rollout instead)")
        shared_v, rows_v = [x.value for x in shared], [x.value for x in rows]
        out, records = program.forward(shared_v, rows_v, ref6.value, save=True)
        marks = ([() if x.perturbed else None for x in shared],
                 [() if x.perturbed else None for x in rows])
        return split(out), (shared_v, rows_v, ref6.value, records, marks)

    def bwd(res, ct_out):
        shared_v, rows_v, ref6_v, records, (shared_marks, row_marks) = res
        perturbed = ([("shared", i) for i, m in enumerate(shared_marks) if m is not None]
                     + [("row", i) for i, m in enumerate(row_marks) if m is not None])
        # a symbolic zero is a row the loss does not use; counts and flags have no derivative
        live = [name for name, ct in zip(program.s.rows, ct_out) if name not in COUNT_ROWS
                and not isinstance(ct, jax.custom_derivatives.SymbolicZero)]
        ct_shared, ct_rows = [None] * len(shared_v), [None] * len(rows_v)
        if perturbed and live:
            ct_live = jnp.stack([ct_out[program.s.rows.index(name)] for name in live])
            grad = program.backward(shared_v, rows_v, ref6_v, records, ct_live, live,
                                    perturbed)
            for k, (kind, i) in enumerate(perturbed):
                if kind == "shared":
                    ct_shared[i] = jnp.sum(grad[k])
                else:
                    ct_rows[i] = grad[k]
        return ct_shared, ct_rows, None

    run.defvjp(fwd, bwd, symbolic_zeros=True)
    return run(shared, rows, ref6)
