import os

import pytest
import torch as th

# Two pytest-xdist workers share the 2 cores; more torch threads per worker only contend for them.
th.set_num_threads(int(os.environ.get("SB3_ADT_TEST_THREADS", "1")))


@pytest.fixture(scope="session")
def minari_root(tmp_path_factory):
    """A session-wide Minari storage in a temporary folder, so tests never touch the user's datasets."""
    root = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    yield root
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


@pytest.fixture(scope="session")
def pendulum_dataset(minari_root):
    """A real Minari dataset of 30 Pendulum-v1 episodes (200 steps each) of mixed quality."""
    from sb3_adt.datasets.pendulum import make_pendulum_dataset

    return make_pendulum_dataset("test/pendulum-mixed-v0", n_episodes=30, seed=0)


@pytest.fixture(scope="module")
def inference_datasets(tmp_path_factory):
    """A small Pendulum and a small PointMaze umaze dataset, in a Minari storage of their own (for one module)."""
    from sb3_adt.datasets import make_pointmaze_dataset
    from sb3_adt.datasets.pendulum import make_pendulum_dataset

    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("inference_minari")))
        yield {
            "pendulum": make_pendulum_dataset("sb3_adt/pendulum-inference-v0", n_episodes=4, seed=0),
            "maze": make_pointmaze_dataset("umaze", n_steps=3000, episode_length=150),
        }
