"""The maze's experiment items: expert data, the closed-loop ImageNav evaluation and the
teacher-forced prompt-use scoring, each run by experiments.runner's stages like Meta-World's
(a `collect` method; an `evaluator` with its `config`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable


@dataclasses.dataclass(frozen=True)
class MazeData:
    """Expert (shortest-path follower) episodes, `episodes` per scene of `scenes` (split specs
    as envs.maze.collect.resolve_scenes reads them: "eval", "train[:12]", a scene's name)."""

    name: str
    scenes: tuple[str, ...]
    episodes: int
    seed: int = 0
    batch: int = 48
    noise: float = 0.0  # DART: the probability of a random move in place of the expert's
    # the goal's distance and bearing in the state vector (envs.maze.collect --pointgoal): the
    # control that tells whether the pipeline navigates once the goal is legible
    pointgoal: bool = False

    # fields added after experiments had finished stages: out of the fingerprint at their defaults
    LATER = ("pointgoal",)

    def collect(self, out: str, *, progress: bool, log) -> dict:
        """Collects (or continues collecting) the episodes into `out`; the marker's figures."""
        from envs.maze.collect import collect, resolve_scenes

        res = collect(
            out,
            resolve_scenes(self.scenes),
            self.episodes,
            seed=self.seed,
            batch=self.batch,
            noise=self.noise,
            pointgoal=self.pointgoal,
            progress=progress,
        )
        scenes = res["scenes"].values()
        return dict(
            episodes=sum(v["episodes"] for v in scenes),
            steps=sum(v["steps"] for v in scenes),
            failed=sum(v["failed"] for v in scenes),
            collection_seconds=round(res.get("seconds", 0.0), 1),
        )


@dataclasses.dataclass(frozen=True)
class MazeEvaluation:
    """eval.habitat of a training run's final checkpoint: `episodes` per scene, band and seed."""

    name: str
    training: str
    scenes: tuple[str, ...]
    episodes: int
    seeds: int
    difficulties: tuple[str, ...] = ("easy", "medium", "hard")
    first_seed: int = 0
    sample: bool = True
    reference: bool = False  # also the expert and a random policy on the same episodes
    decoy_goals: bool = False  # also the model prompted by other episodes' goal images

    LATER = ("decoy_goals",)

    @staticmethod
    def evaluator():
        from eval import habitat

        return habitat

    def config(self, checkpoint: str, data_dir: Callable[[str], str]):
        from envs.maze.collect import resolve_scenes

        return self.evaluator().Config(
            checkpoint=checkpoint,
            scenes=resolve_scenes(self.scenes),
            difficulties=tuple(self.difficulties),
            episodes=self.episodes,
            seeds=self.seeds,
            first_seed=self.first_seed,
            sample=self.sample,
            decoy_goals=self.decoy_goals,
            reference=("expert", "random") if self.reference else (),
        )


@dataclasses.dataclass(frozen=True)
class PromptUse:
    """eval.prompt_use of a training run's final checkpoint: teacher forced on `batches`
    batches of windows of the datasets `data` (their names), with its own, another window's
    and a blank goal."""

    name: str
    training: str
    data: tuple[str, ...]
    batches: int = 8

    @staticmethod
    def evaluator():
        from eval import prompt_use

        return prompt_use

    def config(self, checkpoint: str, data_dir: Callable[[str], str]):
        return self.evaluator().Config(
            checkpoint=checkpoint, data=tuple(data_dir(d) for d in self.data), batches=self.batches
        )
