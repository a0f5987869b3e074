"""Faster train steps with the same maths, applied to an agent from outside (issue 20).

``accelerate(agent, acceleration)`` changes how an agent's steps run, never what they compute,
so it serves every registered agent (plugins included) without touching their code:

- ``"plain"``: the agent as it is.
- ``"channels-last"``: every 4-d weight and every image-shaped input in channels-last memory
  order (NHWC). oneDNN's convolutions work in that order, so in the plain (NCHW) order each conv
  and its backward reorders its input, output and gradients; on this project's small convs that
  reordering cost more than the arithmetic (``bench perf train``, README). The values are the
  same tensors, only laid out differently; sums may run in another order, so losses agree to
  float rounding (tests/test_acceleration.py states the tolerances).

An acceleration applies on the devices where it was measured faster (MEASURED_DEVICES); on any
other device the agent stays plain and ``Accelerated.applied`` says so.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from benchmark.agents import Agent
from benchmark.errors import BenchError

ACCELERATIONS = ("plain", "channels-last")
IMAGE_DIMS = 4  # (N, C, H, W): the tensors that have a memory format to choose
ACTING_METHODS = ("encode_task", "action_logits")
MEASURED_DEVICES = {"channels-last": ("cpu",)}
"""Device types where an acceleration measured faster than "plain" (bench perf train); cuDNN
has its own layout preferences, unmeasured here."""


@dataclass(frozen=True)
class Accelerated:
    """What ``accelerate`` did to an agent."""

    requested: str
    applied: str
    """the acceleration in effect (``requested`` unless the machine could not run it)"""


def to_channels_last(value: Any) -> Any:
    """``value`` with every 4-d tensor in it (a tensor, or a dict's values) in channels-last
    order; anything else unchanged."""
    if isinstance(value, torch.Tensor):
        if value.dim() == IMAGE_DIMS:
            return value.contiguous(memory_format=torch.channels_last)
        return value
    if isinstance(value, dict):
        return {key: to_channels_last(item) for key, item in value.items()}
    return value


def _with_channels_last_inputs(method: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(method)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        return method(*(to_channels_last(arg) for arg in args),
                      **{key: to_channels_last(arg) for key, arg in kwargs.items()})

    return wrapped


def _run_channels_last(agent: Agent) -> None:
    agent.use_memory_format(torch.channels_last)
    # Instance attributes shadow the class's methods, so only this agent changes.
    for name in ("train_step", *ACTING_METHODS):
        setattr(agent, name, _with_channels_last_inputs(getattr(agent, name)))


def check_acceleration(acceleration: str) -> str:
    """``acceleration`` if it is one of ACCELERATIONS, else a one-line BenchError."""
    if acceleration not in ACCELERATIONS:
        raise BenchError(f"unknown acceleration {acceleration!r}; allowed: "
                         f"{', '.join(ACCELERATIONS)}")
    return acceleration


def accelerate(agent: Agent, acceleration: str) -> Accelerated:
    """Make ``agent``'s train steps (and its acting side) run ``acceleration``, in place.

    Idempotent: an agent already running ``acceleration`` is left as it is; switching an
    accelerated agent to another acceleration is refused (build a fresh agent instead)."""
    check_acceleration(acceleration)
    current: Accelerated | None = getattr(agent, "acceleration", None)
    if current is not None:
        if current.requested != acceleration:
            raise BenchError(f"agent {agent.name} already runs acceleration "
                             f"{current.requested!r}; build a fresh agent for {acceleration!r}")
        return current
    applied = acceleration
    if agent.device.type not in MEASURED_DEVICES.get(acceleration, (agent.device.type,)):
        applied = "plain"
    if applied == "channels-last":
        _run_channels_last(agent)
    done = Accelerated(requested=acceleration, applied=applied)
    agent.acceleration = done  # type: ignore[attr-defined]
    return done


__all__ = ["ACCELERATIONS", "Accelerated", "accelerate", "check_acceleration", "to_channels_last"]
