"""Imitation of a classical controller: DAgger pretraining and the behaviour-cloning labels of BC-regularized PPO.

Off by default (`--pretrain-controller`, `--bc-coef`): the shipped policies are learned from scratch. Kept for
the experiments that compare against an imitated start (README, "Learning"). The controller is one of the
simulator's (`trainer.sim.controllers.controller_policy`); its actions are labels in the actor's [-1, 1]
action space. These functions act on a `ppo.Learner` (its env, agent, current step and counters) and are
called by it: this module imports nothing of `ppo`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from marlcc.trainer.sim.controllers import controller_policy

if TYPE_CHECKING:
    from marlcc.trainer.algos.ppo import Learner


@torch.no_grad()
def controller_labels(env: Any, controller: str, obs: torch.Tensor) -> torch.Tensor:
    """The controller's actions in [-1, 1] for observations [..., O] of `env`."""
    scale = env.action_scale.to(obs.device)
    return (controller_policy(env, controller)(obs) / scale).clamp(-1.0, 1.0)


@torch.no_grad()
def drive_and_label(learner: Learner, drive_with_actor: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(obs [B, O], the controller's actions in [-1, 1] [B, A], states [T, E, S]) over `pretrain_steps` vector
    steps, driving with the controller or with the actor's mean (DAgger: the states the actor itself visits).
    The steps count in the learner's frames and episodes."""
    a, e = learner.args, learner.env
    scale = e.action_scale.to(learner.device)
    obs, targets, states = [], [], []
    for _ in range(a.pretrain_steps):
        mask = e.learning_mask.to(learner.device).bool()
        label = controller_labels(e, a.pretrain_controller, learner._next.obs)
        drive = learner.agent.actor(learner._next.obs).clamp(-1.0, 1.0) if drive_with_actor else label
        obs.append(learner._next.obs[mask])
        targets.append(label[mask])
        states.append(learner._next.state)
        learner._next = e.step(torch.where(mask.unsqueeze(-1), drive, label) * scale)
        learner._track_episodes(learner._next)
        learner.global_step += e.num_envs
    return torch.cat(obs), torch.cat(targets), torch.stack(states)


def pretrain(learner: Learner) -> dict[str, float]:
    """Imitation of `pretrain_controller` by DAgger: round 0 drives with the controller, later rounds with the
    actor; every visited observation is labelled with the controller's action and the actor's mean regresses
    onto the aggregate. Normalizer statistics come from the first round. Marks the learner pretrained."""
    a, agent = learner.args, learner.agent
    opt = torch.optim.Adam(agent.actor.net.parameters(), lr=1e-3)
    data_obs, data_tgt = [], []
    for round_ in range(a.pretrain_rounds):
        obs, targets, states = drive_and_label(learner, drive_with_actor=round_ > 0)
        if round_ == 0:
            agent.actor.obs_norm.update(obs)
            agent.critic.obs_norm.update(obs)
            agent.critic.state_norm.update(states)
        data_obs.append(obs)
        data_tgt.append(targets)
        all_obs, all_tgt = torch.cat(data_obs), torch.cat(data_tgt)
        for _ in range(a.pretrain_epochs):
            for idx in torch.randperm(all_obs.shape[0], device=learner.device).split(4096):
                loss = ((agent.actor.mean(all_obs[idx]) - all_tgt[idx]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
    with torch.no_grad():
        mse = ((agent.actor.mean(all_obs) - all_tgt) ** 2).mean().item()
    learner.pretrained = True
    return {"imitation_mse": mse, "imitation_samples": float(all_obs.shape[0])}
