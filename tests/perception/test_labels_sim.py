"""The label-free pipeline on a bare-hand recording of the sim (services/sim, run as a real
process with --truth): its masks match the sim's ground truth."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from common.recording import Recorder
from services.perception.cli import main as cli_main
from services.perception.labels import load_dataset

pytest.importorskip("mujoco")


def test_label_free_masks_match_the_sims_ground_truth(bus, start_service, tmp_path, capsys):
    rec_path = tmp_path / "bare_hand.mcap"
    rec = Recorder(rec_path, bus, ["camera/rgbd", "camera/body", "sim/truth", "robot/state"])
    sim = start_service("services.sim.service", "--scenario", "bare_hand", "--seed", "0", "--truth")
    key = bus.keys.rgbd
    deadline = time.monotonic() + 90
    while rec.counts.get(key, 0) < 60 and time.monotonic() < deadline and sim.alive():
        time.sleep(0.5)
    sim.stop()
    rec.close()
    assert rec.counts.get(key, 0) >= 30, sim.log()[-3000:]
    out = tmp_path / "ds"
    assert cli_main(["label", str(rec_path), "-o", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    ds = load_dataset(out)
    assert len(ds) >= 10 and ds.truth is not None
    ious = np.array([((a > 0) & (b > 0)).sum() / max(((a > 0) | (b > 0)).sum(), 1) for a, b in zip(ds.masks, ds.truth)])
    assert report["label_iou_vs_truth"] >= 0.8 and np.median(ious) >= 0.8, ious
