"""The up-front memory check of :mod:`flockenv.settings`: sizes that cannot fit are refused before anything is
allocated, with the sizes named."""

import pytest

import flockenv
from flockenv.settings import check_memory, make_settings


def test_memory_estimate_grows_with_rows_and_slots():
    small = check_memory(make_settings(n_agents=20, initial_states="random"))
    assert 20 * 1_000 < small < 20 * 20_000  # a few kB a robot
    assert check_memory(make_settings(n_agents=40, initial_states="random")) == 2 * small
    wide = make_settings(n_agents=20, initial_states="random", max_neighbours=19)
    assert check_memory(wide) > small
    settings = make_settings(n_agents=20, initial_states="random")
    assert check_memory(settings, n_swarms=3, python_bytes_per_row=0) < 3 * small


def test_sizes_beyond_the_memory_are_refused_at_once_naming_them():
    with pytest.raises(ValueError, match=r"n_agents=1000000000 need about \d+\.\d GiB"):
        flockenv.parallel_env(n_agents=10**9, initial_states="random")
    settings = make_settings(n_agents=100, initial_states="random")
    with pytest.raises(ValueError, match=r"n_envs=50 swarms of n_agents=100 robots need about"):
        check_memory(settings, n_swarms=50, available=10**6)
    assert check_memory(settings, n_swarms=50, available=10**9) > 0


def test_batched_env_checks_its_swarms():
    pytest.importorskip("stable_baselines3")
    from flockenv.vector import BatchedFlockingEnv

    with pytest.raises(ValueError, match="n_envs=1000000 swarms of n_agents=1000"):
        BatchedFlockingEnv(n_envs=10**6, n_agents=1000, initial_states="random")
