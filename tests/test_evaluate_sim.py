"""The evaluator in the simulator: demo actions replayed through it succeed, and an episode's
outcome depends only on its seed and the policy, not on how episodes are batched."""

import numpy as np
import pytest

from bench.data import load_demos
from bench.evaluate import RandomPolicy, eval_seeds, evaluate
from bench.tasks import get_task

pytestmark = pytest.mark.sim


class ReplayPolicy:
    """Plays back the demo whose first observation is nearest each env's first observation."""

    def __init__(self, trajs):
        self.trajs = trajs
        self.obs0 = np.stack([t.obs[0] for t in trajs])

    def reset(self, num_envs: int) -> None:
        self.t, self.which = 0, None

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.which is None:
            self.which = [int(np.argmin(((self.obs0 - o) ** 2).sum(-1))) for o in obs]
        a = np.zeros((len(obs), self.trajs[0].actions.shape[-1]), np.float32)
        for i, k in enumerate(self.which):
            if self.t < len(self.trajs[k].actions):
                a[i] = self.trajs[k].actions[self.t]
        self.t += 1
        return a


def test_replayed_demos_succeed_however_episodes_are_batched(demo_sets):
    task = get_task("PickCube")
    trajs = load_demos(demo_sets("PickCube").path)
    seeds = eval_seeds(task, [t.seed for t in trajs], episodes_seen=5, episodes_unseen=0)
    assert seeds["seen"] == [trajs[i % 2].seed for i in range(5)]
    # 2 workers x 2 envs: waves of 3 and 2 episodes; 1 x 1: five waves of one
    batched = evaluate(
        ReplayPolicy(trajs), task, seeds, num_workers=2, envs_per_worker=2, progress=False
    )
    single = evaluate(
        ReplayPolicy(trajs), task, seeds, num_workers=1, envs_per_worker=1, progress=False
    )
    # overlap: each wave in two halves (3 -> 1 + 2, 2 -> 1 + 1), one policy copy each
    halves = evaluate(
        ReplayPolicy(trajs),
        task,
        seeds,
        num_workers=2,
        envs_per_worker=2,
        progress=False,
        overlap=True,
    )
    for res in (batched, single, halves):
        r = res.splits["seen"]
        assert r.success_once.all(), r.first_success_step
        # every sub-goal a demo's flags record is reached when its actions are replayed
        assert list(r.reached) == list(task.predicates)
        for k, v in r.reached.items():
            assert all(trajs[i % 2].flags[k].any() for i in range(5)) and v.all(), k
        assert res.env_steps == 5 * task.horizon and res.loop_seconds <= res.seconds
    for res in (single, halves):
        np.testing.assert_array_equal(
            batched.splits["seen"].first_success_step, res.splits["seen"].first_success_step
        )
    # the same seed replays the same way in every wave and env; success comes within the demo
    fst = batched.splits["seen"].first_success_step
    assert len(set(fst[0::2])) == 1 and len(set(fst[1::2])) == 1
    assert (fst <= np.array([trajs[i % 2].num_steps for i in range(5)])).all()


def test_random_policy_rolls_every_split_and_records_each_episode():
    task = get_task("PickCube")
    seeds = {"seen": [0, 1, 2], "unseen": task.unseen_seeds(2)}
    res = evaluate(RandomPolicy(8), task, seeds, num_workers=2, envs_per_worker=2, progress=False)
    ovl = evaluate(
        RandomPolicy(8), task, seeds, num_workers=2, envs_per_worker=2, progress=False, overlap=True
    )
    assert ovl.env_steps == res.env_steps == 5 * task.horizon
    assert list(res.splits) == ["seen", "unseen"] and res.splits["unseen"].seeds == seeds["unseen"]
    m = res.metrics()
    assert m["episodes/seen"] == 3 and m["episodes/unseen"] == 2 and m["eval/env_steps_per_s"] > 0
    lines = res.episodes_csv().strip().splitlines()
    assert len(lines) == 1 + 5
    assert lines[0].split(",")[6:] == [f"reached_{k}" for k in task.predicates]
    for k in task.predicates:  # a rate per split and predicate, the CSV's column its mean
        col = [int(line.split(",")[6 + list(task.predicates).index(k)]) for line in lines[1:4]]
        assert m[f"reached/{k}/seen"] == pytest.approx(np.mean(col))
