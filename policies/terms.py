"""The actor-loss terms through which the supervisor's corrective feedback reaches a policy
directly, not only through the reward and the executed action; shared by the three agents
(`modes.py` says which mode uses which). Actions are in [-1, 1] units."""

from __future__ import annotations

import torch


def hint_term(mean: torch.Tensor, batch: dict, scale: float) -> torch.Tensor:
    """D-COACH: on hinted components, the squared distance from the policy's mean action to
    the executed action moved by `scale` in the hinted direction (clipped to [-1, 1])."""
    hint = batch["hint"]
    hinted = hint != 0
    if not hinted.any():
        return torch.zeros(())
    goal = torch.clamp(batch["action"] + scale * hint, -1.0, 1.0)
    return ((mean - goal) ** 2)[hinted].mean()


def imitation_term(mean: torch.Tensor, batch: dict) -> torch.Tensor:
    """Behaviour cloning of the executed corrections: on the components a correction replaced,
    the squared distance from the policy's mean action to the executed (corrected) action."""
    corrected = batch["corrected"] > 0
    if not corrected.any():
        return torch.zeros(())
    return ((mean - batch["action"]) ** 2)[corrected].mean()


def feedback_loss(
    mean: torch.Tensor, batch: dict, config, use_hints: bool, imitate: bool
) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted sum of the terms the mode asks for, and each term's value for the log."""
    none = torch.zeros(())
    hint = hint_term(mean, batch, config.hint_scale) if use_hints else none
    imitation = imitation_term(mean, batch) if imitate else none
    total = config.hint_weight * hint + config.imitation_weight * imitation
    return total, {"hint_loss": hint.item(), "imitation_loss": imitation.item(),
                   **correction_stats(mean, batch)}  # fmt: skip


@torch.no_grad()
def correction_stats(mean: torch.Tensor, batch: dict) -> dict[str, float | None]:
    """For the learning curve, in every mode: the share of the batch's samples with a
    correction executed, and on them the squared distance from the policy's mean action to
    the executed correction (`to_correction`: whether the policy learnt what the corrections
    knew, or only had them done for it). None where the batch holds no correction."""
    corrected = batch["corrected"] > 0
    rows = corrected.any(-1)
    return {
        "batch_corrected": rows.float().mean().item(),
        "to_correction": ((mean - batch["action"]) ** 2)[corrected].mean().item()
        if corrected.any() else None,
    }  # fmt: skip
