"""MAPPO's checkpoints: :func:`save_checkpoint` (networks, optimisers, value norm, RNG states,
iteration, written atomically), :func:`load_checkpoint` and :class:`CheckpointError`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import torch

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint"]


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read or does not fit these Args."""


def save_checkpoint(path: Path, *, stage: str, iteration: int, actor, critic, opt_a, opt_c, vnorm, rng, gen, args,
                    stage_seconds: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"stage": stage, "iteration": iteration, "actor": actor.state_dict(), "critic": critic.state_dict(),
                "opt_actor": opt_a.state_dict(), "opt_critic": opt_c.state_dict(), "value_norm": vnorm.state_dict(),
                "np_rng": json.dumps(rng.bit_generator.state), "torch_rng": gen.get_state(),
                "args": json.dumps(dataclasses.asdict(args)), "stage_seconds": json.dumps(stage_seconds)}, tmp)
    os.replace(tmp, path)  # never a half-written checkpoint under the real name


def load_checkpoint(path: str) -> dict:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} not found; check --resume/--init-from") from None
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad file
        raise CheckpointError(f"checkpoint {path} is corrupt or not a MAPPO checkpoint ({type(e).__name__}: {e}); "
                              "use an earlier checkpoint or restart the stage") from None
    need = {"stage", "iteration", "actor", "critic", "opt_actor", "opt_critic", "value_norm", "np_rng", "torch_rng"}
    if not isinstance(ck, dict) or not need <= set(ck):
        raise CheckpointError(f"checkpoint {path} lacks {sorted(need - set(ck) if isinstance(ck, dict) else need)}; "
                              "it was not written by autonomy.policy.mappo")
    return ck
