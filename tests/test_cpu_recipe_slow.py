"""`make test-slow`: the cpu recipe (input-state noise, action chunks) beats the old recipe
(neither) in closed loop.

Same demos, same small CoTPC, same budget (3000 x 64 samples), same seen seeds; only the
`cpu` profile's remedies differ. About 10 minutes on a 2-core CPU.
"""

import dataclasses

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.sim]


def test_cpu_recipe_beats_the_old_recipe_in_closed_loop(sim_workdir):
    from bench.data import load_demos, select_obs
    from bench.demos import ensure_demos
    from bench.evaluate import evaluate
    from bench.policies import get_policy
    from bench.policies.cotpc.train import train
    from bench.tasks import get_task

    task = get_task("PickCube")
    cpu_model, cpu_train = get_policy("cotpc").make_configs("cpu")
    info = ensure_demos(task, 50, sim_workdir, workers=2, progress=False)
    trajs = select_obs(load_demos(info.path), task.obs_index(), task.obs_dim)
    keys = [task.ground_truth_keys(t.flags) for t in trajs]
    seen = {"seen": [t.seed for t in trajs[:40]]}
    old_model = dataclasses.replace(cpu_model, action_chunk=1)
    rates = {}
    for name, model, noise in (
        ("old", old_model, 0.0),
        ("cpu", cpu_model, cpu_train.state_noise),
    ):
        tcfg = dataclasses.replace(cpu_train, iters=3000, warmup_iters=300, state_noise=noise)
        policy = train(trajs, keys, model, tcfg, progress=False, obs_index=task.obs_index())
        rates[name] = (
            evaluate(policy, task, seen, num_workers=2, progress=False).splits["seen"].rate
        )
    assert cpu_train.state_noise > 0 and cpu_model.action_chunk > 1
    assert rates["cpu"] >= rates["old"] + 0.15, rates
