"""Camera frames resized at load and kept on disk: the resize is Pillow's antialiased bilinear,
the frame store holds what memory would, is built once, rebuilt when the dataset changes,
and a build that dies leaves nothing a later read would take for a store."""

import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from agents.common.resize import resize_frames
from agents.data import Demonstrations
from agents.datasets import open_dataset
from agents.datasets.frame_store import FrameCache, FrameStore
from agents.datasets.lerobot_writer import write_lerobot

SOURCE = (24, 32)  # the cameras' size in the dataset (H, W)
SIZE = (12, 20)  # what they are resized to
LENGTHS = (9, 6, 11)
CAMERAS = ("images/top", "images/wrist")


def episodes(seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for n in LENGTHS:
        obs = {name: rng.integers(0, 256, (n, *SOURCE, 3), dtype=np.uint8)
               for name in ("top", "wrist")}  # fmt: skip
        obs["state"] = rng.normal(size=(n, 2)).astype(np.float32)
        out.append({"observations": obs, "actions": rng.normal(size=(n, 2)).astype(np.float32)})
    return out


def write(folder: Path, seed: int = 0) -> Path:
    """A LeRobot v3.0 folder with two PNG cameras (lossless: frames compare exactly)."""
    return write_lerobot(episodes(seed), folder, fps=10, video_codec=None, overwrite=True)


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return write(tmp_path / "ds")


def pillow(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    image = Image.fromarray(frame).resize((size[1], size[0]), Image.Resampling.BILINEAR)
    return np.asarray(image)


def test_resize_is_pillows_bilinear_on_any_leading_shape():
    frames = np.random.default_rng(1).integers(0, 256, (2, 3, *SOURCE, 3), dtype=np.uint8)
    resized = resize_frames(frames, SIZE)
    assert resized.shape == (2, 3, *SIZE, 3) and resized.dtype == np.uint8
    for index in np.ndindex(2, 3):
        np.testing.assert_array_equal(resized[index], pillow(frames[index], SIZE))
    gray = frames[0, :, ..., :1]
    np.testing.assert_array_equal(
        resize_frames(gray, SIZE)[1, ..., 0], pillow(gray[1, ..., 0], SIZE)
    )
    assert resize_frames(frames, SOURCE) is frames


def test_downscaling_averages_instead_of_sampling():
    """A one-pixel checkerboard shrunk 4x is mid-grey: sampling would give black or white."""
    board = (np.indices((64, 64)).sum(0) % 2 * 255).astype(np.uint8)
    small = resize_frames(np.repeat(board[None, ..., None], 3, -1), (16, 16))
    assert np.abs(small.astype(int) - 127.5).max() <= 8


def test_resize_refuses_what_is_not_uint8_frames():
    with pytest.raises(ValueError, match=r"uint8 \(\.\.\., H, W, C\).*float32"):
        resize_frames(np.zeros((2, 8, 8, 3), np.float32), (4, 4))


def test_video_frames_are_resized_as_they_are_decoded(tmp_path: Path):
    folder = write_lerobot(episodes()[:1], tmp_path / "av1", fps=10, video_codec="av1")
    source = open_dataset(folder)
    full = source.episode(0)["observations"]
    small = source.episode(0, image_size=SIZE)["observations"]
    for key in CAMERAS:
        assert full[key].shape == (LENGTHS[0], *SOURCE, 3)
        np.testing.assert_array_equal(small[key], resize_frames(full[key], SIZE))
    np.testing.assert_array_equal(small["state"], full["state"])


def read(dataset: Path, cache: FrameCache | None, **options) -> Demonstrations:
    return Demonstrations.from_dataset(open_dataset(dataset), min_length=7, image_size=SIZE,
                                       frame_cache=cache, **options)  # fmt: skip


def test_store_holds_what_memory_holds(dataset: Path, tmp_path: Path):
    memory = read(dataset, None)
    stored = read(dataset, FrameCache(tmp_path / "cache"))
    assert list(stored.observations) == list(memory.observations)
    assert stored.resized_from == memory.resized_from == {k: (*SOURCE, 3) for k in CAMERAS}
    np.testing.assert_array_equal(stored.episode_ends, [9, 20])  # the 6-step episode dropped
    for key in CAMERAS:
        store, frames = stored.observations[key], memory.observations[key]
        assert isinstance(store, FrameStore) and store.shape == frames.shape == (20, *SIZE, 3)
        np.testing.assert_array_equal(np.asarray(store), frames)
        rows = np.array([[3, 3], [19, 0], [-1, 7]])  # windows repeat rows at episode edges
        np.testing.assert_array_equal(store[rows], frames[rows])
        np.testing.assert_array_equal(store[5], frames[5])
        np.testing.assert_array_equal(store[2:17:3], frames[2:17:3])
        with pytest.raises(IndexError, match="out of range for 20 frames"):
            store[np.array([20])]
        # DataLoader workers get the store pickled: it reopens its file.
        np.testing.assert_array_equal(pickle.loads(pickle.dumps(store))[rows], frames[rows])
    np.testing.assert_array_equal(stored.observations["state"], memory.observations["state"])
    # Exactly the first episode's frames, resized, in the first rows.
    first = episodes()[0]["observations"]["top"]
    np.testing.assert_array_equal(stored.observations["images/top"][:9], resize_frames(first, SIZE))


def test_store_is_reused_and_rebuilt_when_the_dataset_changes(dataset: Path, tmp_path: Path,
                                                              monkeypatch):  # fmt: skip
    cache = FrameCache(tmp_path / "cache")
    read(dataset, cache)
    built = sorted(cache.folder.glob("*.npy"))
    assert len(built) == 2
    stamps = [p.stat().st_mtime_ns for p in built]
    source = open_dataset(dataset)
    asked: list[str] = []
    original = source.reader.read
    monkeypatch.setattr(
        source.reader, "read", lambda i, keys, sizes: asked.extend(keys) or original(i, keys, sizes)
    )
    Demonstrations.from_dataset(source, min_length=7, image_size=SIZE, frame_cache=cache)
    assert not any("images" in key for key in asked), "a stored camera was decoded again"
    assert [p.stat().st_mtime_ns for p in sorted(cache.folder.glob("*.npy"))] == stamps
    write(dataset, seed=1)  # the same folder, new frames
    again = read(dataset, cache)
    rebuilt = sorted(cache.folder.glob("*.npy"))
    assert len(rebuilt) == 2 and set(rebuilt).isdisjoint(built), "the stale stores are left"
    new = episodes(seed=1)[0]["observations"]["wrist"]
    np.testing.assert_array_equal(again.observations["images/wrist"][:9], resize_frames(new, SIZE))


def test_each_size_and_selection_is_its_own_store(dataset: Path, tmp_path: Path):
    cache = FrameCache(tmp_path / "cache")
    read(dataset, cache)
    small = Demonstrations.from_dataset(open_dataset(dataset), min_length=7, image_size=8,
                                        frame_cache=cache)  # fmt: skip
    assert small.observations["images/top"].shape == (20, 8, 8, 3)
    some = Demonstrations.from_dataset(open_dataset(dataset, episodes=[2]), image_size=SIZE,
                                       frame_cache=cache)  # fmt: skip
    assert some.observations["images/top"].shape == (11, *SIZE, 3)
    assert len(list(cache.folder.glob("*.npy"))) == 6


def test_a_failed_build_leaves_no_file(dataset: Path, tmp_path: Path, monkeypatch):
    cache = FrameCache(tmp_path / "cache")
    source = open_dataset(dataset)
    calls = []

    def read_two(index, keys, sizes):
        calls.append(index)
        if len(calls) == 2:
            raise RuntimeError("disk gone")
        return original(index, keys, sizes)

    original = source.reader.read
    monkeypatch.setattr(source.reader, "read", read_two)
    with pytest.raises(RuntimeError, match="disk gone"):
        Demonstrations.from_dataset(source, image_size=SIZE, frame_cache=cache)
    assert list(cache.folder.iterdir()) == []


KILLED_BUILD = """
import os, signal, sys
from agents.data import Demonstrations
from agents.datasets import open_dataset
from agents.datasets.frame_store import FrameCache

source = open_dataset(sys.argv[1])
original, calls = source.reader.read, []

def read(index, keys, sizes):
    calls.append(index)
    if len(calls) == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return original(index, keys, sizes)

source.reader.read = read
Demonstrations.from_dataset(source, image_size=(12, 20), frame_cache=FrameCache(sys.argv[2]))
"""


def test_a_killed_build_leaves_no_store_and_the_next_build_cleans_up(dataset: Path,
                                                                      tmp_path: Path):  # fmt: skip
    folder = tmp_path / "cache"
    run = subprocess.run([sys.executable, "-c", textwrap.dedent(KILLED_BUILD), str(dataset),
                          str(folder)], cwd=Path(__file__).parents[2])  # fmt: skip
    assert run.returncode == -9
    left = sorted(p.name for p in folder.iterdir())
    assert left and all(name.endswith(".partial") for name in left), left
    assert not list(folder.glob("*.npy"))
    demos = read(dataset, FrameCache(folder))
    assert sorted(p.suffix for p in folder.iterdir()) == [".npy", ".npy"]
    assert demos.observations["images/top"].shape == (20, *SIZE, 3)


def test_a_store_of_the_wrong_length_is_built_again(dataset: Path, tmp_path: Path):
    cache = FrameCache(tmp_path / "cache")
    read(dataset, cache)
    victim = sorted(cache.folder.glob("*.npy"))[0]
    with open(victim, "r+b") as file:  # cut short, as a full disk would
        file.truncate(os.path.getsize(victim) - 100)
    with pytest.raises(ValueError, match="bytes, its header"):
        FrameStore(victim)
    demos = read(dataset, cache)
    np.testing.assert_array_equal(np.asarray(demos.observations["images/top"]),
                                  read(dataset, None).observations["images/top"])  # fmt: skip


def test_frame_store_needs_a_dataset_on_disk(tmp_path: Path):
    with pytest.raises(ValueError, match="LeRobot, robomimic or zarr dataset on disk"):
        Demonstrations.from_dataset(episodes(), frame_cache=FrameCache(tmp_path))


def test_image_size_naming_no_camera_is_refused(dataset: Path):
    with pytest.raises(ValueError, match=r"\['state'\], which are not camera keys.*images/top"):
        Demonstrations.from_dataset(open_dataset(dataset), image_size={"state": 4})
    with pytest.raises(ValueError, match="not camera keys"):
        Demonstrations.from_dataset(episodes(), image_size={"cam": 4})


@pytest.mark.parametrize("given", [["96", "80"], ["96x80"], ["96X80"]])
def test_cli_image_size_forms(given: list[str]):
    from cot_gym.cli import build_parser

    args = build_parser().parse_args(["train", "--image-size", *given, "--frame-store"])
    assert args.image_size == (96, 80) and args.frame_store is True
    square = build_parser().parse_args(["train", "--image-size", "64", "--frame-store", "/c"])
    assert square.image_size == (64, 64) and square.frame_store == "/c"


def test_cli_image_size_refuses_other_forms(capsys):
    from cot_gym.cli import build_parser

    for bad in (["96", "80", "3"], ["0x96"], ["big"]):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["train", "--image-size", *bad])
        assert "--image-size: expected H W, HxW or one size N" in capsys.readouterr().err


def test_a_task_env_is_checked_against_the_resized_frames(dataset: Path):
    import gymnasium as gym

    from cot_gym.dataset_bridge import open_for_task

    keys = ["observation.images.top=pixels", "observation.state=agent_pos"]
    actions = gym.spaces.Box(-1, 1, (2,))

    def env_space(size: tuple[int, int]) -> gym.spaces.Dict:
        return gym.spaces.Dict({"pixels": gym.spaces.Box(0, 255, (*size, 3), np.uint8),
                                "agent_pos": gym.spaces.Box(-1, 1, (2,))})  # fmt: skip

    # An env at the resized size, or at the dataset's (predict resizes its frames), is fine.
    for size in (SIZE, SOURCE):
        open_for_task(str(dataset), "pusht", "pixels_agent_pos", env_space(size), actions,
                      obs_keys=keys, image_size=SIZE)  # fmt: skip
    with pytest.raises(ValueError, match=r"\(12, 20, 3\).*resized\) are not those.*\(8, 8, 3\)"):
        open_for_task(str(dataset), "pusht", "pixels_agent_pos", env_space((8, 8)), actions,
                      obs_keys=keys, image_size=SIZE)  # fmt: skip
