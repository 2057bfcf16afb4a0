"""A cached file is made once however many processes need it at the same time."""

import multiprocessing
import os
import time
from pathlib import Path

from services.core.files import made_once


def make_or_find(path: str, makers: str) -> None:
    with made_once(Path(path)) as missing:
        if missing:
            with open(makers, "a") as log:
                log.write(f"{os.getpid()}\n")
            time.sleep(0.5)  # long enough that the other process asks while this one makes it
            Path(path).write_text("made")


def test_two_processes_needing_one_file_make_it_once(tmp_path):
    path, makers = tmp_path / "cache" / "model.bin", tmp_path / "makers.txt"
    context = multiprocessing.get_context("spawn")
    processes = [context.Process(target=make_or_find, args=(str(path), str(makers))) for _ in "ab"]
    for process in processes:
        process.start()
    for process in processes:
        process.join(30)
        assert process.exitcode == 0
    assert path.read_text() == "made"
    assert len(makers.read_text().split()) == 1  # the other one waited and found it


def test_a_file_already_there_is_not_made_again(tmp_path):
    path = tmp_path / "done.bin"
    path.write_text("old")
    with made_once(path) as missing:
        assert not missing
    assert path.read_text() == "old"


def test_what_a_killed_writer_left_half_written_goes_when_the_file_is_next_made(tmp_path):
    path = tmp_path / "model.safetensors"
    left = tmp_path / "model.safetensors.4242.1.partial"  # atomic_write's name in a dead process
    other = tmp_path / "other.safetensors.4242.1.partial"
    left.write_bytes(b"half")
    other.write_bytes(b"half")
    with made_once(path) as missing:
        assert missing and not left.exists()
    assert other.exists()  # another file's writer may still be alive: its lock is not held
