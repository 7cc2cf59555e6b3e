"""Task model: which manipulation task a sequence of grasp primitives comes from.

Each task is a first-order Markov chain over primitives: an initial
distribution and a transition matrix, both learned by counting over
demonstrations with ``alpha`` pseudo-counts per entry (so an unseen
transition is never impossible). A new demonstration is classified by the
log-likelihood of its primitive sequence under each task, posterior over
tasks with a uniform (or configured) prior, MAP.

With ``collapse=True`` repeated consecutive primitives are merged first, so
the model sees the order of primitives and not how long each is held.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from acq_common.errors import ModelError, ModelFileError, NotEnoughDataError
from formats.regions import PRIMITIVES

from .grasp import normalise_label, read_model_json
from .stats import log_normalise

MODEL_KIND = "handle.task_model"


def collapse_repeats(seq: Sequence[str]) -> list[str]:
    """``[a, a, b, b, a] -> [a, b, a]``."""
    return [s for i, s in enumerate(seq) if i == 0 or s != seq[i - 1]]


@dataclass
class TaskModel:
    """Per task: ``initial`` (T, G) and ``transitions`` (T, G, G) counts; probabilities are smoothed."""

    tasks: tuple[str, ...]
    states: tuple[str, ...]
    initial_counts: np.ndarray
    transition_counts: np.ndarray
    alpha: float = 1.0
    collapse: bool = False

    def __post_init__(self) -> None:
        self.initial_counts = np.asarray(self.initial_counts, dtype=np.float64)
        self.transition_counts = np.asarray(self.transition_counts, dtype=np.float64)
        t, g = len(self.tasks), len(self.states)
        if self.initial_counts.shape != (t, g) or self.transition_counts.shape != (t, g, g):
            raise ModelError(f"task model counts must be ({t}, {g}) and ({t}, {g}, {g})")
        if self.alpha <= 0:
            raise ModelError("smoothing alpha must be positive")

    @classmethod
    def train(
        cls,
        demos: Mapping[str, Sequence[Sequence[str]]],
        *,
        states: Sequence[str] = PRIMITIVES,
        alpha: float = 1.0,
        collapse: bool = False,
    ) -> "TaskModel":
        """Learn from ``{task: [primitive sequence, ...]}``."""
        if not demos:
            raise NotEnoughDataError("no task demonstrations given")
        states = tuple(normalise_label(s) for s in states)
        index = {s: i for i, s in enumerate(states)}
        tasks = tuple(demos)
        init = np.zeros((len(tasks), len(states)))
        trans = np.zeros((len(tasks), len(states), len(states)))
        for k, task in enumerate(tasks):
            seqs = [cls._encode(seq, index, collapse) for seq in demos[task]]
            seqs = [s for s in seqs if len(s)]
            if not seqs:
                raise NotEnoughDataError(f"task {task!r} has no non-empty demonstration")
            for s in seqs:
                init[k, s[0]] += 1
                np.add.at(trans[k], (s[:-1], s[1:]), 1.0)
        return cls(tasks, states, init, trans, alpha=alpha, collapse=collapse)

    @staticmethod
    def _encode(seq: Sequence[str], index: Mapping[str, int], collapse: bool) -> np.ndarray:
        seq = [normalise_label(s) for s in seq]
        if collapse:
            seq = collapse_repeats(seq)
        unknown = sorted(set(seq) - set(index))
        if unknown:
            raise ModelError(f"primitives not in the task model's states: {', '.join(unknown)}")
        return np.array([index[s] for s in seq], dtype=np.int64)

    @property
    def initial(self) -> np.ndarray:
        c = self.initial_counts + self.alpha
        return c / c.sum(axis=1, keepdims=True)

    @property
    def transitions(self) -> np.ndarray:
        """P(G_k = j | G_k-1 = i, task): (T, G, G), rows sum to 1."""
        c = self.transition_counts + self.alpha
        return c / c.sum(axis=2, keepdims=True)

    def log_likelihood(self, seq: Sequence[str]) -> np.ndarray:
        """log P(sequence | task) for every task: (T,)."""
        s = self._encode(seq, {x: i for i, x in enumerate(self.states)}, self.collapse)
        if len(s) == 0:
            raise NotEnoughDataError("an empty primitive sequence cannot be classified")
        ll = np.log(self.initial[:, s[0]])
        return ll + np.log(self.transitions[:, s[:-1], s[1:]]).sum(axis=1)

    def classify(self, seq: Sequence[str], prior: Sequence[float] | None = None) -> tuple[str, np.ndarray]:
        """MAP task and the posterior over tasks."""
        logp = self.log_likelihood(seq)
        if prior is not None:
            pr = np.asarray(prior, dtype=np.float64)
            if pr.shape != logp.shape or np.any(pr <= 0):
                raise ModelError(f"task prior needs {len(self.tasks)} positive values")
            logp = logp + np.log(pr / pr.sum())
        post = np.exp(log_normalise(logp))
        return self.tasks[int(np.argmax(post))], post

    def to_dict(self) -> dict:
        return {
            "kind": MODEL_KIND,
            "version": 1,
            "tasks": list(self.tasks),
            "states": list(self.states),
            "alpha": self.alpha,
            "collapse": self.collapse,
            "initial_counts": self.initial_counts.tolist(),
            "transition_counts": self.transition_counts.tolist(),
            "initial": self.initial.tolist(),
            "transitions": self.transitions.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "") -> "TaskModel":
        if not isinstance(d, dict) or d.get("kind") != MODEL_KIND:
            raise ModelFileError(f"{where}: not a task model (kind must be {MODEL_KIND!r})")
        try:
            return cls(
                tuple(d["tasks"]), tuple(d["states"]), d["initial_counts"], d["transition_counts"],
                alpha=float(d["alpha"]), collapse=bool(d.get("collapse", False)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{where}: malformed task model ({exc})") from exc

    def save(self, path: str | os.PathLike) -> None:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=1)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TaskModel":
        return cls.from_dict(read_model_json(path, "task model"), os.fspath(path))
