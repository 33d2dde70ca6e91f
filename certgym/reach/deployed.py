"""The deployed policy, as the reach loop sees it: `Deployed` (the module CROWN bounds, and the
function the real closed loop calls) and the check that the deployed forward pass is the IEEE
float32 one that `Network(..., float32=True)` bounds (`_check_float32`, run by `Deployed`).
`certgym.reach.step` holds the verified step that uses them.
"""

from __future__ import annotations

import copy
from typing import NoReturn

import numpy as np
import torch
from torch import nn

from certgym.policy import Affine, action_kind, extract_actor
from certgym.policy.sb3 import scratch as mark_scratch


class Deployed:
    """The deployed policy: `module` (what CROWN bounds) and `act` (what the real closed loop
    calls: SB3's `predict(deterministic=True)`, or the module itself in float32)."""

    def __init__(self, policy, action: str | None):
        # The bounds are computed on the CPU: a model trained on a GPU is bounded through a
        # CPU copy of its actor (the same float32 weights), and acts on its own device.
        if hasattr(policy, "predict") and hasattr(policy, "policy"):
            self.module = extract_actor(policy).cpu()
            self.kind = action_kind(policy)
            self._model = policy
        elif isinstance(policy, nn.Module):
            if action not in ("box", "discrete"):
                raise ValueError(
                    f"reach: a torch policy needs action='box' or action='discrete', got {action!r}"
                )
            on_cpu = all(t.device.type == "cpu" for t in (*policy.parameters(), *policy.buffers()))
            self.module = (policy if on_cpu else copy.deepcopy(policy).cpu()).eval()
            self.kind = action
            self._model = None
        else:
            raise TypeError(
                f"reach: policy must be an SB3 model or a torch module, got {type(policy).__name__}"
            )
        _check_float32(policy)

    def act(self, obs: np.ndarray, scratch: bool = False) -> np.ndarray:
        """The actions for a batch of observations. `scratch=True`: the caller rewrites obs
        next and reads nothing from it, so SB3's steps may overwrite it (`_predict`)."""
        if self._model is not None:
            policy = getattr(self._model, "policy", self._model)  # (a replica holds a policy)
            if _plain_predict(self._model, policy, obs):
                return _predict(policy, obs, scratch)
            return self._model.predict(obs, deterministic=True)[0]
        with torch.no_grad():
            out = self.module(torch.as_tensor(obs, dtype=torch.float32))
        return out.argmax(-1).numpy() if self.kind == "discrete" else out.numpy()

    def shareable(self) -> bool:
        """Whether other threads or processes may act with copies of this policy (`replica`):
        a torch module, or an SB3 model whose `predict` is SB3's own. One of its own is called
        as it is, on one thread, since its side effects would be split among the copies."""
        return self._model is None or _sb3_predict(self._model)

    def replica(self) -> Deployed:
        """The same policy, for another thread to `act` with at the same time: SB3's `predict`
        keeps its distribution on the policy, so an SB3 policy is copied (`model.predict` is
        its policy's `predict`); a torch module keeps nothing and is shared.

        A policy that holds tensors computed from its parameters (gSDE's exploration noise)
        cannot be deep-copied; it is rebuilt as SB3 loads a saved one, from its constructor
        parameters and its state dict (the same weights, so the same deterministic actions)."""
        if self._model is None:
            return self
        if not self.shareable():  # (simulate then keeps every state on one thread)
            raise TypeError(
                f"Deployed.replica: {type(self._model).__name__} has a predict of its own, "
                "which a copy of its policy would not call"
            )
        policy = self._model.policy
        try:
            copied = copy.deepcopy(policy)
        except RuntimeError:
            copied = type(policy)(**policy._get_constructor_parameters())
            copied.load_state_dict(policy.state_dict())
            copied.to(policy.device)
        copied.set_training_mode(False)
        twin = copy.copy(self)
        twin._model = copied
        return twin


def _sb3_predict(obj) -> bool:
    """Whether an SB3 algorithm's or policy's `predict` is SB3's own (not its class's, nor one
    set on the object): an algorithm's calls its policy's."""
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.policies import BasePolicy

    base = BaseAlgorithm if isinstance(obj, BaseAlgorithm) else BasePolicy
    return type(obj).predict is base.predict and "predict" not in vars(obj)


def _plain_predict(model, policy, obs) -> bool:
    """Whether SB3's `model.predict(obs, deterministic=True)` is `_predict`'s steps on this
    batch: a model (or policy) and policy that keep SB3's own `predict` and `obs_to_tensor`,
    on the CPU, a flat (non-image) Box observation space, and obs a C-contiguous, writeable,
    16-byte aligned float32 array of a batch of its shape. (The alignment: torch's products
    through MKL can round differently for inputs that start elsewhere, and predict's own copy
    of the array is a fresh, aligned allocation.)"""
    from gymnasium import spaces
    from stable_baselines3.common.policies import BasePolicy
    from stable_baselines3.common.preprocessing import is_image_space

    space = getattr(policy, "observation_space", None)
    return (
        isinstance(policy, BasePolicy)
        and (model is policy or _sb3_predict(model))
        and _sb3_predict(policy)
        and type(policy).obs_to_tensor is BasePolicy.obs_to_tensor
        and "obs_to_tensor" not in vars(policy)
        and policy.device.type == "cpu"
        and isinstance(space, spaces.Box)
        and space.dtype == np.float32
        and not is_image_space(space)
        and isinstance(obs, np.ndarray)
        and obs.dtype == np.float32
        and obs.flags.c_contiguous
        and obs.flags.writeable  # (torch.from_numpy warns about a read-only array)
        and obs.ctypes.data % 16 == 0
        and obs.shape[1:] == space.shape
    )


def _predict(policy, obs: np.ndarray, scratch: bool = False) -> np.ndarray:
    """`policy.predict(obs, deterministic=True)[0]` where `_plain_predict` holds: SB3's steps in
    its order, less the copy of the array that `obs_to_tensor` makes (`np.array(obs)`), which
    costs about a tenth of the sampled check (the batch's images are megabytes). The tensor
    shares the array's memory; `_predict` only reads it, unless `scratch`: then a
    `CenteredExtractor` centres it in place (`certgym.policy.sb3.scratch`), which saves
    writing another array of its size. That needs obs 64-byte aligned, as torch's own
    allocations are (the product then reads its input where the centred copy would have
    started). The same float32 inputs give the same actions, bit for bit
    (tests/reach/test_check.py compares them with `predict`)."""
    from gymnasium import spaces

    if any(m.training for m in policy.modules()):  # (predict's first step: a no-op, and
        policy.set_training_mode(False)  # not a cheap one, once every module is in eval mode)
    t = torch.from_numpy(obs)
    if scratch and obs.ctypes.data % 64 == 0:
        mark_scratch(t)
    with torch.no_grad():
        actions = policy._predict(t, deterministic=True)
    actions = actions.cpu().numpy().reshape((-1, *policy.action_space.shape))
    if isinstance(policy.action_space, spaces.Box):
        if policy.squash_output:
            actions = policy.unscale_action(actions)
        else:
            actions = np.clip(actions, policy.action_space.low, policy.action_space.high)
    return actions


def _check_float32(policy) -> None:
    """Refuse, by name, settings under which the deployed forward pass is not the IEEE float32
    one that CROWN bounds (`Network(..., float32=True)`, `certgym.policy.layers`): TF32 or
    bfloat16 products, subnormal inputs read as 0, convolutions by NNPACK's Winograd or FFT
    kernels (used when oneDNN is off), and on CUDA convolutions (cuDNN picks Winograd, FFT
    or TF32 algorithms) and divisions (computed as a product with the reciprocal)."""

    def refuse(what: str, fix: str) -> NoReturn:
        raise ValueError(
            f"reach: {what}; the bounds model the deployed pass in IEEE float32 arithmetic "
            f"(certgym.policy.layers): {fix}"
        )

    try:
        prec = torch.get_float32_matmul_precision()
    except RuntimeError:  # (torch's newer per-backend settings, mixed)
        got = {
            f"torch.backends.{k}.fp32_precision": getattr(_backend(k), "fp32_precision", "(none)")
            for k in ("cuda.matmul", "mkldnn.matmul", "cudnn.conv", "mkldnn.conv")
        }
        refuse(
            f"torch's float32 precision settings are mixed: {got}",
            "set the matmul ones to 'ieee'",
        )
    if prec != "highest":
        refuse(
            f"torch.get_float32_matmul_precision() is {prec!r} (also what "
            "torch.backends.cuda.matmul.allow_tf32 = True sets), which lets torch compute "
            "float32 matrix products in TF32 or bfloat16",
            "call torch.set_float32_matmul_precision('highest')",
        )
    for name in ("mkldnn", "mkldnn.matmul", "mkldnn.conv"):
        value = getattr(_backend(name), "fp32_precision", "none")
        if value not in ("none", "ieee"):
            refuse(
                f"torch.backends.{name}.fp32_precision is {value!r}",
                "set it to 'ieee' (or 'none')",
            )
    if float((torch.tensor([2.0**-140], dtype=torch.float32) * 2.0)[0]) == 0.0:
        refuse(
            "float32 subnormal numbers are read as 0 (torch.set_flush_denormal(True))",
            "call torch.set_flush_denormal(False)",
        )
    module = policy.policy if hasattr(policy, "policy") else policy
    has_conv = any(isinstance(m, nn.Conv2d) for m in module.modules())
    onednn = torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled
    if has_conv and not onednn:
        refuse(
            "the policy has convolutions and oneDNN is off or missing "
            f"(torch.backends.mkldnn.is_available() {torch.backends.mkldnn.is_available()}, "
            f".enabled {torch.backends.mkldnn.enabled}), so torch may run them as NNPACK's "
            "Winograd or FFT kernels",
            "use a torch build with oneDNN (the PyPI and CPU wheels) and leave it enabled",
        )
    if any(t.device.type == "cuda" for t in (*module.parameters(), *module.buffers())):
        if torch.backends.cuda.matmul.allow_tf32:
            refuse(
                "the policy runs on CUDA with torch.backends.cuda.matmul.allow_tf32",
                "set it to False",
            )
        actor = extract_actor(policy) if hasattr(policy, "policy") else module
        divided = any(isinstance(m, Affine) and m.divisor is not None for m in actor.modules())
        if has_conv or divided:
            refuse(
                "the policy runs on CUDA with "
                + (
                    "convolutions (cuDNN may pick Winograd, FFT or TF32 algorithms)"
                    if has_conv
                    else "an image division (CUDA divides by the float32 reciprocal, while the "
                    "bounds take the CPU's correctly rounded quotient of constant pixels)"
                ),
                "verify and deploy it on the CPU (model.policy.to('cpu'))",
            )


def _backend(name: str):
    """torch.backends.<name> (dotted), or None where this torch has no such setting."""
    obj = torch.backends
    for part in name.split("."):
        obj = getattr(obj, part, None)
    return obj
