"""Q-learning with Boltzmann exploration (Section II-A): the learner without feedback."""

from __future__ import annotations

import numpy as np

from pipeline.engine import AgentSpec
from pipeline.learners.base import Learner
from pipeline.policy import boltzmann_log_weights
from pipeline.task import ReachTask


class QLearning(Learner):
    """Pr_q(a|s) ∝ exp(Q(s, a)/τ); Q(s, a) += α(r + γ·max Q(s') - Q(s, a)); τ ← τ·decay per episode.

    ``Q_``: ``(S, A)``; ``tau_``: this episode's temperature.
    """

    kind = "q"

    def __init__(self, task: ReachTask, agent: AgentSpec, episodes: int, seed: int, run: int = 0) -> None:
        super().__init__(task, agent, episodes, seed, run)
        self.Q_ = np.zeros((task.n_states, task.n_actions))
        self.tau_ = agent.tau

    def log_weights(self, s: int, t: int) -> np.ndarray:
        return boltzmann_log_weights(self.Q_[s], self.tau_)

    def step(self, s: int, a: int, t: int, r: float, s_next: int, terminal: bool, f: int) -> None:
        super().step(s, a, t, r, s_next, terminal, f)
        Q, agent = self.Q_, self.agent
        target = r if terminal else r + agent.gamma * Q[s_next].max()
        Q[s, a] = Q[s, a] + agent.alpha * (target - Q[s, a])

    def end_episode(self) -> float:
        self.tau_ *= self.agent.tau_decay
        return super().end_episode()
