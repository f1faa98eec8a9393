"""Output paths are checked before the work: files for folders and folders for files, paths under
files, and files tracked by git (never overwritten without force)."""

import shutil
import subprocess

import pytest

from navintent_torch.utils.outputs import OutputPathError, check_output_dir, check_output_file, tracked_files


def test_files_and_folders(tmp_path):
    (tmp_path / "f").write_text("x")
    (tmp_path / "d").mkdir()
    assert check_output_file(tmp_path / "new" / "a.pt") == tmp_path / "new" / "a.pt"
    assert check_output_dir(tmp_path / "d") == tmp_path / "d"
    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    with pytest.raises(OutputPathError, match="is a folder"):
        check_output_file(tmp_path / "d")
    with pytest.raises(OutputPathError, match="is a file"):
        check_output_dir(tmp_path / "f")
    for p in (tmp_path / "f" / "a.pt", tmp_path / "f" / "x" / "y.pt"):
        with pytest.raises(OutputPathError, match="lies under"):
            check_output_file(p)
    with pytest.raises(OutputPathError, match="lies under"):
        check_output_dir(tmp_path / "f" / "sub")
    with pytest.raises(OutputPathError, match=r"\.json"):
        check_output_file(tmp_path / "a.txt", suffix=".json")
    with pytest.raises(OutputPathError, match="no path"):
        check_output_file("")
    assert not (tmp_path / "new").exists()  # checking creates nothing
    assert issubclass(OutputPathError, ValueError)


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_tracked_files_are_not_overwritten_without_force(tmp_path):
    repo = tmp_path / "repo"
    (repo / "results").mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    (repo / "model.pt").write_text("committed")
    (repo / "results" / "results.json").write_text("committed too")
    (repo / "results" / "other.txt").write_text("untracked")
    subprocess.run(["git", "-C", str(repo), "add", "model.pt", "results/results.json"], check=True)
    assert [p.name for p in tracked_files(repo / "results")] == ["results.json"]
    with pytest.raises(OutputPathError, match="tracked by git.*--force"):
        check_output_file(repo / "model.pt")
    assert check_output_file(repo / "model.pt", force=True) == repo / "model.pt"
    assert check_output_file(repo / "results" / "other.txt") == repo / "results" / "other.txt"
    with pytest.raises(OutputPathError, match="results.json"):
        check_output_dir(repo / "results", writes=("results.json", "*.png"))
    assert check_output_dir(repo / "results", writes=("*.png",)) == repo / "results"
    assert check_output_dir(repo / "results", writes=("results.json",), tracked_ok=True)
    assert (repo / "model.pt").read_text() == "committed"
