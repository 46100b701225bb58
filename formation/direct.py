"""A compiled function called without TorchDynamo at each call: for the simulator's step.

``torch.compile`` runs every call through TorchDynamo: it checks the guards of the cached graphs (about 500 for the
step: one per tensor property, global and constant it read) and goes through AOTAutograd's runtime wrappers before
the graph runs. For the step at 1024 envs that was 0.15-0.3 ms of a 1.0-1.9 ms compiled call on this machine
(`benchmarks/sim_direct.py`). :class:`DirectCall` compiles the same way (TorchDynamo, then inductor, with inductor's
caches), keeps the graph that inductor returns and calls it itself with the flat list of input tensors.

What it relies on, and checks when it builds a graph:

- the function is pure and its arguments are tensors, NamedTuples of tensors, or constants (anything hashable);
  a graph is kept per combination of the constants and of the tensors' shapes and dtypes (the guards it
  replaces: the function's code and the globals it reads do not change while a process runs);
- which outputs are inputs passed through, or repeats of another output, depends only on that combination: it is
  read once from an eager call, and the graph returns the other outputs, each once, in order;
- the graph's answer on the arguments it was built with equals TorchDynamo's, output for output, bit for bit.
"""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any

import torch

_TENSOR = "tensor"
_GRAPHS: dict = {}
"""Every graph built in this process, by (function, argument spec, tensor shapes and dtypes): shared by all the
DirectCalls of one function, so a new simulator (each chain stage builds its own) reuses the graphs an earlier one
built instead of tracing and compiling again (2-3 s a graph)."""


def _is_tensor_tuple(x: Any) -> bool:
    return isinstance(x, tuple) and hasattr(x, "_fields") and len(x) > 0 and all(
        isinstance(v, torch.Tensor) for v in x)


def flatten_args(args: tuple) -> tuple[list[torch.Tensor], tuple]:
    """The tensors of ``args`` in order and the static rest: per argument ``_TENSOR``, a NamedTuple type of
    tensors, or ``("const", value)``."""
    leaves: list[torch.Tensor] = []
    spec = []
    for a in args:
        if isinstance(a, torch.Tensor):
            leaves.append(a)
            spec.append(_TENSOR)
        elif _is_tensor_tuple(a):
            leaves.extend(a)
            spec.append(type(a))
        else:
            spec.append(("const", a))
    return leaves, tuple(spec)


def unflatten_args(spec: tuple, leaves) -> list:
    out, i = [], 0
    for s in spec:
        if s is _TENSOR:
            out.append(leaves[i])
            i += 1
        elif isinstance(s, tuple):
            out.append(s[1])
        else:
            n = len(s._fields)
            out.append(s(*leaves[i:i + n]))
            i += n
    return out


def _flatten_out(out: Any) -> tuple[list, list]:
    """Output leaves (tensors or None) and the output's shape: per element of the returned tuple, ``_TENSOR``,
    None, or a NamedTuple type."""
    leaves, shape = [], []
    for x in out if isinstance(out, tuple) and not hasattr(out, "_fields") else (out,):
        if x is None or isinstance(x, torch.Tensor):
            leaves.append(x)
            shape.append(_TENSOR)
        elif _is_tensor_tuple(x):
            leaves.extend(x)
            shape.append(type(x))
        else:
            raise TypeError(f"DirectCall: output element of type {type(x).__name__} is not a tensor or NamedTuple")
    return leaves, shape


class _Graph:
    """One compiled graph and how its outputs make the function's."""

    def __init__(self, fn: Callable, args: tuple, leaves: list[torch.Tensor], spec: tuple):
        eager = fn(*args)
        out_leaves, self.shape = _flatten_out(eager)
        self.single = not (isinstance(eager, tuple) and not hasattr(eager, "_fields"))
        # where each output leaf comes from: ("none",), ("in", j), ("dup", earlier leaf), ("out", graph output m)
        self.plan: list[tuple] = []
        fresh: list[int] = []
        for i, x in enumerate(out_leaves):
            if x is None:
                self.plan.append(("none",))
            elif (j := next((j for j, t in enumerate(leaves) if x is t), None)) is not None:
                self.plan.append(("in", j))
            elif (k := next((k for k in range(i) if out_leaves[k] is x), None)) is not None:
                self.plan.append(("dup", k))
            else:
                self.plan.append(("out", len(fresh)))
                fresh.append(i)

        def flat(*tensors):
            got, _ = _flatten_out(fn(*unflatten_args(spec, tensors)))
            return tuple(got[i] for i in fresh)

        # a code object of its own: TorchDynamo keeps its cache (and counts recompiles) per code object
        flat = types.FunctionType(flat.__code__.replace(), flat.__globals__, flat.__name__, flat.__defaults__,
                                  flat.__closure__)

        kept: dict = {}

        def backend(gm, example_inputs):
            from torch._inductor.compile_fx import compile_fx

            kept["fn"], kept["inputs"] = compile_fx(gm, example_inputs), list(example_inputs)
            return kept["fn"]

        reference = torch.compile(flat, backend=backend, dynamic=False, fullgraph=True)(*leaves)
        if "fn" not in kept:
            raise RuntimeError("DirectCall: TorchDynamo did not hand a graph to the backend")
        order = []
        for t in kept["inputs"]:
            j = next((j for j, x in enumerate(leaves) if x is t), None)
            if j is None:
                raise RuntimeError("DirectCall: a graph input is not one of the argument tensors")
            order.append(j)
        self.order, self.graph = order, kept.pop("fn")
        kept.clear()  # TorchDynamo's cache keeps the backend alive: not these tensors
        direct = self.graph(*[leaves[j] for j in order])
        if len(direct) != len(fresh) or not all(a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
                                                for a, b in zip(direct, reference, strict=True)):
            raise RuntimeError("DirectCall: the graph called directly differs from TorchDynamo's call")

    def __call__(self, leaves: list[torch.Tensor]):
        got = self.graph(*[leaves[j] for j in self.order])
        outs: list = []
        for p in self.plan:
            kind = p[0]
            outs.append(got[p[1]] if kind == "out" else leaves[p[1]] if kind == "in" else
                        outs[p[1]] if kind == "dup" else None)
        result, i = [], 0
        for s in self.shape:
            if s is _TENSOR:
                result.append(outs[i])
                i += 1
            else:
                n = len(s._fields)
                result.append(s(*outs[i:i + n]))
                i += n
        return result[0] if self.single else tuple(result)


class DirectCall:
    """``fn`` compiled by TorchDynamo and inductor once per process and combination of its constant arguments and its
    tensors' shapes and dtypes, then called as inductor's graph alone (see the module docstring). Arguments by
    position only. ``graphs`` holds the keys of the graphs this instance has called."""

    def __init__(self, fn: Callable):
        self.fn = fn
        self.graphs: dict = {}

    def __call__(self, *args):
        leaves, spec = flatten_args(args)
        key = (spec, tuple((t.shape, t.dtype) for t in leaves))
        graph = self.graphs.get(key)
        if graph is None:
            graph = _GRAPHS.get((self.fn, key))
            if graph is None:
                graph = _GRAPHS[(self.fn, key)] = _Graph(self.fn, args, leaves, spec)
            self.graphs[key] = graph
        return graph(leaves)
