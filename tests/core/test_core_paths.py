"""Output paths are checked before work: one line, nothing created."""

import os

import pytest

from colibri_core.paths import OutputPathError, check_output_dir, check_output_file


def test_writable_new_and_existing_paths_pass_and_nothing_is_created(tmp_path):
    assert check_output_dir(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    assert check_output_file(tmp_path / "c" / "x.json") == tmp_path / "c" / "x.json"
    check_output_dir(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_impossible_paths_are_one_line(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    for call, message in ((lambda: check_output_dir(afile, "--out"), "--out " + str(afile) + ": exists and is not"),
                          (lambda: check_output_dir(afile / "x"), f"{afile} is a file, not a folder"),
                          (lambda: check_output_file(afile / "x.json", "--json"), f"--json {afile / 'x.json'}: cannot"),
                          (lambda: check_output_file(tmp_path, "--json"), "is a folder, not a file")):
        with pytest.raises(OutputPathError) as exc:
            call()
        assert message in str(exc.value) and "\n" not in str(exc.value)
    assert afile.read_text() == "keep"


def test_a_folder_that_cannot_be_written_is_refused(tmp_path):
    # /proc refuses new entries even to root; a chmod'ed folder covers an ordinary user
    with pytest.raises(OutputPathError, match="cannot write in /proc"):
        check_output_dir("/proc/colibri-out")
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(OutputPathError, match="cannot write in"):
            check_output_dir(ro / "run")
