"""`handover perception ...`: the label-free training pipeline of the hand segmentation network.

    handover perception label RECORDING.mcap -o DATASET      bare-hand recording -> masks, no annotation
    handover perception train DATASET -o MODEL.pt            train the FCN from scratch (progress bar)
    handover perception eval MODEL.pt DATASET                pixel accuracy, fwIoU, mean IoU, hand IoU
    handover calibrate RECORDING.mcap -o camera_pose.json    camera pose in base (ChArUco on the gripper)

A recording is an MCAP file of the bus (``handover record``) with camera/rgbd and camera/body,
e.g. of the sim's bare_hand scenario; with robot/state in it, the robot's own points near the
palm are kept out of the masks; with sim/truth in it (the sim run with --truth), `label` also
stores the ground-truth masks and prints how well the label-free masks match them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common.errors import HandoverError


def _label(args: argparse.Namespace) -> int:
    import numpy as np

    from services.perception.labels import (
        LabelConfig, label_frame, mask_iou, paired_frames, read_recording, read_robot_states, truth_sample, write_dataset,
    )

    cfg = LabelConfig(radius_m=args.radius, close_px=args.close, size=args.size, min_points=args.min_points,
                      min_palm_coverage=args.min_palm_coverage)
    samples, ious = [], []
    n_frames = 0
    robot_distance = None
    for rec in args.recordings:
        states = read_robot_states(rec)
        if len(states) and robot_distance is None:
            from common.robot.collision import SphereModel
            from services.perception.pipeline import sphere_robot_distance

            robot_distance = sphere_robot_distance(SphereModel().spheres)
        bodies, stream = read_recording(rec)
        for k, (frame, body, truth) in enumerate(paired_frames(stream, bodies)):
            n_frames += 1
            if k % args.every:
                continue
            if args.from_truth:
                if truth is None:
                    continue
                s = truth_sample(frame, body, truth, cfg)
            else:
                s = label_frame(frame, body, cfg, truth, states.q_at(frame.header.stamp_ns), robot_distance)
            if s is None:
                continue
            samples.append(s)
            if s.truth is not None and not args.from_truth:
                ious.append(mask_iou(s.mask, s.truth))
            if args.max_frames and len(samples) >= args.max_frames:
                break
    meta = {"recordings": [str(r) for r in args.recordings], "frames_read": n_frames,
            "labels": "sim ground truth" if args.from_truth else "label-free (palm crop + morphological close)",
            "radius_m": cfg.radius_m, "close_px": cfg.close_px}
    if ious:
        meta["label_iou_vs_truth"] = float(np.mean(ious))
    ds = write_dataset(args.output, samples, meta)
    print(json.dumps({"dataset": str(args.output), **{k: v for k, v in ds.meta.items() if k != "recordings"}}, indent=2))
    return 0


def _train(args: argparse.Namespace) -> int:
    from services.perception.labels import load_dataset
    from services.perception.train import train

    data = load_dataset(args.dataset)
    t = time.perf_counter()
    res = train(data, args.output, arch=args.arch, steps=args.steps, batch=args.batch, lr=args.lr,
                seed=args.seed, device=args.device, threads=args.threads, crop=args.crop,
                distractors=args.distractors, init=args.init, held=args.held,
                held_skin=args.held_skin, held_smooth=args.held_smooth)
    out = {"model": str(args.output), "arch": args.arch, "steps": res.steps, "seconds": round(time.perf_counter() - t, 1),
           "first_loss": round(res.losses[0], 4), "final_loss": round(sum(res.losses[-20:]) / len(res.losses[-20:]), 4),
           "val": res.val.as_dict() if res.val else None}
    print(json.dumps(out, indent=2))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from services.perception.labels import load_dataset
    from services.perception.train import evaluate

    data = load_dataset(args.dataset)
    met = evaluate(args.model, data, args.device, use_truth=not args.labels)
    against = "ground truth" if (data.truth is not None and not args.labels) else "dataset labels"
    print(f"{met.n_images} images, against {against}")
    print(f"pixel accuracy  {100 * met.pixel_accuracy:6.2f} %   (paper 99.7 %)")
    print(f"fwIoU           {100 * met.fw_iou:6.2f} %   (paper 99.5 %)")
    print(f"mean IoU        {100 * met.mean_iou:6.2f} %   (paper 68.0 %)")
    print(f"hand IoU        {100 * met.hand_iou:6.2f} %")
    if args.json:
        print(json.dumps(met.as_dict()))
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from common.geometry import matrix_to_pose
    from services.perception.calibrate import BoardSpec, solve, views_from_recording
    from services.perception.drivers import save_camera_pose

    spec = BoardSpec(args.squares_x, args.squares_y, args.square, args.marker, args.dictionary)
    poses, dets, K = views_from_recording(args.recording, spec, max_speed=args.max_speed)
    if len(dets) < args.min_views:
        raise HandoverError(f"the board was seen at {len(dets)} still arm poses; need at least {args.min_views}: "
                            "move the arm through more poses that show the board to the camera")
    cal = solve(poses, dets, K)
    info = {"views": cal.samples, "rms_px": round(cal.rms_px, 3), "recording": str(args.recording),
            "board": {"squares": [spec.squares_x, spec.squares_y], "square_m": spec.square_m, "marker_m": spec.marker_m,
                      "dictionary": spec.dictionary},
            "board_in_tcp": {"position": cal.T_grip_board[:3, 3].tolist()}}
    save_camera_pose(args.output, matrix_to_pose(cal.T_base_cam), info)
    print(json.dumps({"camera_pose_file": str(args.output), **info,
                      "position": cal.T_base_cam[:3, 3].tolist()}, indent=2))
    return 0


def _add_calibrate_args(cp: argparse.ArgumentParser) -> None:
    cp.add_argument("recording", type=Path, metavar="RECORDING.mcap",
                    help="camera/rgbd + robot/state while the gripper shows the board at several still poses")
    cp.add_argument("-o", "--output", type=Path, required=True, metavar="camera_pose.json")
    cp.add_argument("--squares-x", type=int, default=5)
    cp.add_argument("--squares-y", type=int, default=7)
    cp.add_argument("--square", type=float, default=0.04, help="square side, m")
    cp.add_argument("--marker", type=float, default=0.03, help="marker side, m")
    cp.add_argument("--dictionary", default="DICT_5X5_100")
    cp.add_argument("--max-speed", type=float, default=0.01, help="joint speed (rad/s) under which the arm counts as still")
    cp.add_argument("--min-views", type=int, default=5)
    cp.set_defaults(func=_calibrate, cmd="calibrate")


def calibrate_main(argv: list[str] | None = None) -> int:
    """`handover calibrate RECORDING.mcap -o camera_pose.json`: ChArUco hand-eye calibration."""
    p = argparse.ArgumentParser(prog="handover calibrate", description=(
        "Camera pose in the robot base from a ChArUco board held by the gripper. Record camera/rgbd and "
        "robot/state (`handover record`) while the arm holds the board still at 6+ poses facing the camera, "
        "then run this on the recording; point source.camera_pose_file at the output."))
    _add_calibrate_args(p)
    args = p.parse_args(argv)
    try:
        return args.func(args)
    except HandoverError as exc:
        print(f"handover calibrate: {exc}", file=sys.stderr)
        return 2


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="handover perception", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)

    lp = sub.add_parser("label", help="bare-hand recording(s) -> label-free training masks")
    lp.add_argument("recordings", nargs="+", type=Path, metavar="RECORDING.mcap")
    lp.add_argument("-o", "--output", type=Path, required=True, metavar="DATASET", help="output directory")
    lp.add_argument("--radius", type=float, default=0.20, help="crop radius around the palm, m (default 0.20)")
    lp.add_argument("--close", type=int, default=7, help="morphological close kernel, px at the output size (default 7)")
    lp.add_argument("--size", type=int, default=160, help="network input side, px (default 160)")
    lp.add_argument("--min-points", type=int, default=200, help="skip frames with fewer cropped points")
    lp.add_argument("--every", type=int, default=1, help="use every N-th paired frame")
    lp.add_argument("--min-palm-coverage", type=float, default=0.5,
                    help="skip frames where less of the palm has depth (dark skin, gloves: the mask would miss the hand)")
    lp.add_argument("--max-frames", type=int, default=0, help="stop after this many samples (0 = all)")
    lp.add_argument("--from-truth", action="store_true",
                    help="masks from the sim's ground truth instead (evaluation sets with objects; not for training claims)")
    lp.set_defaults(func=_label)

    tp = sub.add_parser("train", help="train the hand segmentation network from scratch")
    tp.add_argument("dataset", type=Path, metavar="DATASET")
    tp.add_argument("-o", "--output", type=Path, required=True, metavar="MODEL.pt")
    tp.add_argument("--arch", choices=("light", "fpn_resnet50"), default="light")
    tp.add_argument("--steps", type=int, default=1500)
    tp.add_argument("--batch", type=int, default=16)
    tp.add_argument("--lr", type=float, default=3e-3)
    tp.add_argument("--seed", type=int, default=0)
    tp.add_argument("--device", default="auto", help="auto | cpu | cuda[:N]")
    tp.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    tp.add_argument("--distractors", type=float, default=0.6,
                    help="share of images with pasted random not-hand shapes (annotation-free negatives; 0 = off)")
    tp.add_argument("--held", type=float, default=0.0,
                    help="share of images with an object pasted as if held: over the hand's middle, "
                         "fingers in front on one side (annotation-free negatives inside the hand's outline; 0 = off)")
    tp.add_argument("--held-skin", type=float, default=0.0,
                    help="share of the held objects pasted in the image's own hand colour, so that colour alone "
                         "does not tell hand from object (0 = off)")
    tp.add_argument("--held-smooth", type=float, default=0.0,
                    help="share of the other held objects drawn without grain, as the sim renders objects, so "
                         "grain alone does not tell a paste from a smooth white bottle (0 = off)")
    tp.add_argument("--init", type=Path, metavar="MODEL.pt", help="fine-tune this checkpoint instead of starting from scratch")
    tp.add_argument("--crop", type=int, default=0, help="train on random windows of this side (multiple of 32; 0 = whole images)")
    tp.set_defaults(func=_train)

    ep = sub.add_parser("eval", help="pixel accuracy, fwIoU, mean IoU and hand IoU of a model on a dataset")
    ep.add_argument("model", type=Path, metavar="MODEL.pt")
    ep.add_argument("dataset", type=Path, metavar="DATASET")
    ep.add_argument("--device", default="auto")
    ep.add_argument("--labels", action="store_true", help="score against the dataset's labels even when it has ground truth")
    ep.add_argument("--json", action="store_true", help="also print the metrics as one JSON line")
    ep.set_defaults(func=_eval)

    _add_calibrate_args(sub.add_parser("calibrate", help="camera pose in base from a ChArUco board held by the gripper"))
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except HandoverError as exc:
        print(f"handover perception {args.cmd}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
