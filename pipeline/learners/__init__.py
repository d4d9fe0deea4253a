"""The learners, one stepper class each, chosen by name from :data:`LEARNERS`.

Q-learning (:class:`QLearning`), Policy Shaping (:class:`PolicyShaping`) and CLEAR feeding
Policy Shaping (:class:`CLEAR`), written in the order of Sections II-III. The plain
reference (:func:`pipeline.reference.run_reference`) and live teaching
(:class:`pipeline.teach.TeachLearner`) drive the same objects; the engine's numpy step and
compiled kernel are their fast twins. Adding a learner: docs/developing.md.
"""

from __future__ import annotations

from pipeline.engine import AgentSpec
from pipeline.learners.base import Learner
from pipeline.learners.clear import CLEAR, BatchedPairClassifier, PairClassifier, SklearnPairClassifier
from pipeline.learners.policy_shaping import PolicyShaping
from pipeline.learners.q_learning import QLearning
from pipeline.task import ReachTask

#: Learner kind (``AgentSpec.kind``) -> its stepper class.
LEARNERS: dict[str, type[Learner]] = {cls.kind: cls for cls in (QLearning, PolicyShaping, CLEAR)}


def make_learner(task: ReachTask, agent: AgentSpec, episodes: int, seed: int, run: int = 0,
                 classifier: PairClassifier | None = None) -> Learner:
    """The stepper of ``agent.kind`` (run ``run`` selects the random stream); ``classifier`` is CLEAR's."""
    cls = LEARNERS[agent.kind]
    if classifier is None:
        return cls(task, agent, episodes, seed, run)
    return cls(task, agent, episodes, seed, run, classifier=classifier)  # type: ignore[call-arg]  # the learners that take one


__all__ = ["CLEAR", "LEARNERS", "BatchedPairClassifier", "Learner", "PairClassifier", "PolicyShaping", "QLearning",
           "SklearnPairClassifier", "make_learner"]
