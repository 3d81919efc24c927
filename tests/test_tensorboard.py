"""TensorBoard: a training run's event file holds exactly the tags that docs/algorithms.md lists, and a
run that --overwrite replaces leaves no stale event file behind."""

import glob
import json
import os
import re

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from conftest import ROOT, run_main


def documented_tags(row: str) -> set:
    """The backquoted tags of one row of the TensorBoard table in docs/algorithms.md."""
    with open(os.path.join(ROOT, "docs", "algorithms.md")) as f:
        section = f.read().split("## TensorBoard\n")[1]
    line = next(line for line in section.splitlines() if line.startswith(f"| {row} |"))
    return set(re.findall(r"`([a-z_0-9]+/[a-z_0-9]+)`", line))


@pytest.mark.parametrize("script", ["bc.py", "td3_bc.py", "iql.py"])
def test_event_file_holds_the_tags_the_docs_list(tiny_dataset, tmp_path, script):
    out = tmp_path / "run"
    out.mkdir()
    (out / "results.json").write_text("{}")  # a finished run that --overwrite replaces
    (out / "events.out.tfevents.0.stale").write_bytes(b"an old run's curves")
    run_main(script, "--dataset", tiny_dataset, "--iterations", "100", "--eval-every", "100",
             "--eval-episodes", "1", "--eval-layouts", "1", "--batch-size", "8", "--out", out,
             "--overwrite")
    assert json.load(open(out / "results.json"))["curve"][-1]["iteration"] == 100
    events = glob.glob(str(out / "events.out.tfevents.*"))
    assert len(events) == 1 and not events[0].endswith(".stale"), events
    accumulator = EventAccumulator(events[0])
    accumulator.Reload()
    tags = set(accumulator.Tags()["scalars"])
    assert tags == documented_tags(f"`{script}`") | documented_tags("every training script")
    for tag in tags:
        assert [event.step for event in accumulator.Scalars(tag)] == [100], tag
