"""A Hub repo id (``lerobot/pusht``) opens from where LeRobot and the Hugging Face hub cache
keep downloads, after the literal path; nothing is downloaded, and a miss lists every place."""

from pathlib import Path

import numpy as np
import pytest
from ecosystem_files import episodes, write_lerobot_v3

from agents.data import Demonstrations
from agents.datasets import detect_format, open_dataset
from cot_gym.cli import main

REPO = "lerobot/pusht"
LENGTHS = [18, 20]


@pytest.fixture
def home(tmp_path: Path, monkeypatch) -> Path:
    """An empty ``HF_HOME``, no other Hugging Face variables, a working folder without
    ``./lerobot/pusht``."""
    for name in ("HF_LEROBOT_HOME", "HF_HUB_CACHE", "XDG_CACHE_HOME"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    return tmp_path / "hf"


def snapshot(cache: Path, revision: str, main: str | None = None, ref: str = "main") -> Path:
    """A dataset at ``cache/datasets--lerobot--pusht/snapshots/<revision>`` (``refs/<ref>`` ->
    ``main`` when given), as ``snapshot_download`` leaves it."""
    repo = cache / "datasets--lerobot--pusht"
    folder = write_lerobot_v3(repo / "snapshots" / revision, episodes(LENGTHS, size=96))
    if main is not None:
        (repo / "refs").mkdir(exist_ok=True)
        (repo / "refs" / ref).write_text(main)
    return folder


def test_a_repo_id_opens_from_hf_lerobot_home(home: Path, tmp_path: Path, monkeypatch) -> None:
    default = write_lerobot_v3(home / "lerobot" / REPO, episodes(LENGTHS))  # $HF_HOME/lerobot
    assert open_dataset(REPO).reader.path == default
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lr"))
    folder = write_lerobot_v3(tmp_path / "lr" / REPO, episodes([5]))
    assert detect_format(REPO) == "lerobot"
    source = open_dataset(REPO)
    assert source.reader.path == folder and source.reader.episode_lengths == [5]


@pytest.mark.parametrize("where", ["HF_HOME/hub", "HF_HUB_CACHE", "HF_LEROBOT_HOME/hub"])
def test_a_repo_id_opens_from_a_snapshot_cache(home: Path, tmp_path: Path, monkeypatch,
                                               where) -> None:  # fmt: skip
    cache = {"HF_HOME/hub": home / "hub", "HF_HUB_CACHE": tmp_path / "cache",
             "HF_LEROBOT_HOME/hub": tmp_path / "lr" / "hub"}[where]  # fmt: skip
    if where == "HF_HUB_CACHE":
        monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lr"))
    snapshot(cache, "0123abc")  # an older revision, left beside the current one
    current = snapshot(cache, "4567def", main="4567def\n")
    source = open_dataset(REPO)
    assert source.reader.path == current
    demos = Demonstrations.from_dataset(REPO)  # what learn("lerobot/pusht") reads
    assert demos.episode_ends.tolist() == np.cumsum(LENGTHS).tolist()
    assert demos.info["path"] == str(current)


def test_the_only_snapshot_serves_without_refs(home: Path) -> None:
    only = snapshot(home / "hub", "89ab")
    assert open_dataset(REPO).reader.path == only
    snapshot(home / "hub", "cdef")
    with pytest.raises(ValueError, match=r"2 snapshots \(89ab, cdef\) and no refs \(main, v3"):
        open_dataset(REPO)


def test_lerobots_own_cache_is_read_at_its_version_tag(home: Path) -> None:
    # LeRobot 0.6.1 downloads revision "v3.0": its cache has refs/v3.0, no refs/main.
    cache = home / "lerobot" / "hub"
    snapshot(cache, "0123abc")
    tagged = snapshot(cache, "4567def", main="4567def", ref="v3.0")
    assert open_dataset(REPO).reader.path == tagged


def test_the_literal_path_comes_first(home: Path) -> None:
    write_lerobot_v3(home / "lerobot" / REPO, episodes(LENGTHS))
    here = write_lerobot_v3(Path(REPO), episodes([7]))  # ./lerobot/pusht
    assert open_dataset(REPO).reader.path == here


def test_a_missing_repo_id_names_every_place_looked(home: Path, tmp_path: Path, capsys) -> None:
    places = [home / "lerobot" / REPO, home / "lerobot/hub/datasets--lerobot--pusht",
              home / "hub/datasets--lerobot--pusht"]  # fmt: skip
    with pytest.raises(FileNotFoundError) as error:
        open_dataset(REPO)
    for place in places:
        assert str(place) in str(error.value)
    assert "nothing is downloaded" in str(error.value)
    with pytest.raises(FileNotFoundError, match="nor a Hub dataset on this machine"):
        Demonstrations.from_dataset(REPO)
    with pytest.raises(SystemExit) as exit_info:  # an error, not a Minari collection
        main(["train", "--task", "pusht", "--dataset", REPO, "--steps", "1",
              "--datasets-dir", str(tmp_path / "minari"), "--no-progress"])  # fmt: skip
    assert exit_info.value.code == 2
    message = capsys.readouterr().err
    assert str(places[-1]) in message and "ends in -v<N>" in message
    assert not (tmp_path / "minari").exists()


def test_cot_gym_train_takes_a_repo_id(home: Path, tmp_path: Path) -> None:
    snapshot(home / "hub", "4567def", main="4567def")
    out = tmp_path / "run"
    assert main(["train", "--task", "pusht", "--obs", "pixels_agent_pos", "--dataset", REPO,
                 "--steps", "2", "--batch-size", "4", "--num-workers", "0", "--n-clusters", "2",
                 "--eval-episodes", "0", "--checkpoint-every", "0", "--no-progress",
                 "--out", str(out)]) == 0  # fmt: skip
    from agents import CotAgent

    info = CotAgent.load(out / "model.zip", device="cpu").dataset_info
    assert info["path"] == str(home / "hub/datasets--lerobot--pusht/snapshots/4567def")
    assert np.isclose(info["fps"], 10.0)
