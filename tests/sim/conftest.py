import pytest

from tacvla.sim import make_demonstrator, make_env


def run_until(env, expert, phase: str, seed: int = 0, limit: int = 80):
    """Run the expert from a reset until it enters `phase`; returns the last observation."""
    obs, _ = env.reset(seed=seed)
    expert.reset(seed=seed)
    for _ in range(limit):
        obs, *_ = env.step(expert.act(obs))
        if expert.phase == phase:
            return obs
    raise AssertionError(f"expert never reached phase {phase!r} in {limit} steps")


@pytest.fixture(scope="session")
def env_cache():
    """One environment per (task, condition), shared by the tests (building one costs ~1 s)."""
    cache = {}

    def get(task: str, condition: str = "nominal"):
        if (task, condition) not in cache:
            env = make_env(task, condition=condition)
            cache[task, condition] = (env, make_demonstrator(env))
        return cache[task, condition]

    yield get
    for env, _ in cache.values():
        env.close()
