"""`make test-slow`: the cpu recipe (input-state noise) beats the old recipe in closed loop.

Same demos, same small CoTPC, same budget (3000 x 64 samples), same seen seeds; only the
`cpu` profile's remedy differs. About 10 minutes on a 2-core CPU.
"""

import dataclasses

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.sim]


def test_cpu_recipe_beats_the_old_recipe_in_closed_loop(sim_workdir):
    from bench.cotpc.train import train
    from bench.data import load_demos, select_obs
    from bench.demos import ensure_demos
    from bench.evaluate import evaluate
    from bench.policies import get_policy
    from bench.tasks import get_task

    task = get_task("PickCube")
    cpu_model, cpu_train = get_policy("cotpc").make_configs("cpu")
    info = ensure_demos(task, 50, sim_workdir, workers=2, progress=False)
    trajs = select_obs(load_demos(info.path), task.obs_index(), task.obs_dim)
    keys = [task.ground_truth_keys(t.flags) for t in trajs]
    seen = {"seen": [t.seed for t in trajs[:40]]}
    rates = {}
    for noise in (0.0, cpu_train.state_noise):
        tcfg = dataclasses.replace(cpu_train, iters=3000, warmup_iters=300, state_noise=noise)
        policy = train(trajs, keys, cpu_model, tcfg, progress=False, obs_index=task.obs_index())
        rates[noise] = (
            evaluate(policy, task, seen, num_workers=2, progress=False).splits["seen"].rate
        )
    assert cpu_train.state_noise > 0
    assert rates[cpu_train.state_noise] >= rates[0.0] + 0.15, rates
