"""Command line of the motion-capture tool: the parser, and one sub-command per module of jobs/.

Exit codes: 0 success, 1 a job that failed at run time (a device error), 2 bad usage or bad input.
Errors go to stderr as one sentence naming the file, offset or frame.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys
from pathlib import Path

from core.errors import DeviceError, InputError, UsageError

ROOT = Path(__file__).resolve().parent
SHIPPED_STREAMS = ROOT / "data" / "streams"

EXAMPLES = {
    "devices": "python cli.py devices\n  python cli.py devices --json",
    "decode": "python cli.py decode --device xbus data/streams/xbus.bin\n"
              "  python cli.py decode --device xsens-mvn --position-unit auto data/streams/xsens-mvn.pcap > samples.jsonl",
    "replay": "python cli.py replay data/streams/xsens-mvn.pcap --device xsens-mvn --to udp://127.0.0.1:9763\n"
              "  python cli.py replay data/streams/xbus.bin --device xbus --pty --speed 2\n"
              "  python cli.py replay session.mcap --speed 1",
    "record": "python cli.py record xsens-mvn@udp://0.0.0.0:9763 xbus@serial:///dev/ttyUSB0?baud=921600 "
              "--out session.mcap --subject P01 --chair armchair-3 --meta room=lab2\n"
              "  python cli.py record joycon@hid://057e:2007 --out joycon.mcap --duration 60\n"
              "  python cli.py record xsens-mvn@udp://0.0.0.0:9763 --out s.mcap --preview --save s.rrd",
    "preview": "python cli.py preview xsens-mvn@udp://0.0.0.0:9763 --fits udp://127.0.0.1:9770 --chair chair.ply\n"
               "  python cli.py preview session.mcap --speed 2\n"
               "  python cli.py preview session.mcap --speed 0 --save session.rrd\n"
               "  python cli.py preview xsens-mvn@udp://0.0.0.0:9763 --web --out today.mcap",
    "inspect": "python cli.py inspect session.mcap\n  python cli.py inspect session.mcap --check\n"
               "  python cli.py inspect session.mcap --report session-report.html",
    "calibrate": "python cli.py calibrate session.mcap --pose npose --at 2.0\n"
                 "  python cli.py calibrate session.mcap --pose tpose --at 12.5 --window 1.5",
    "convert": "python cli.py convert take.mvnx take.npz --skeleton mvnx\n"
               "  python cli.py convert take.mvnx take.bvh --rig mvn\n"
               "  python cli.py convert take.npz take.bvh --rig smpl --unit m --up z --fps 30\n"
               "  python cli.py convert mocap.bvh mocap.npz --map cmu\n"
               "  python cli.py convert 14_27.bvh 14_27.npz --height 1.70\n"
               "  python cli.py convert take.bvh take.npz --unit m --first-frame rest\n"
               "  python cli.py convert amass_seq.npz seq.bvh --rig mvn\n"
               "  python cli.py convert session.mcap session.npz\n"
               "  python cli.py convert session.mcap take.npz --as motion\n"
               "  python cli.py convert session.mcap take.mvnx --device-id suit\n"
               "  python cli.py convert export.txt imu.csv\n"
               "  python cli.py convert clip.asset clip.npz",
    "fuse": "python cli.py fuse --imu take.mvnx --fits kinect_fits/ --out fused.npz --report fused.json\n"
            "  python cli.py fuse --imu session.mcap --fits fits.npz --chair chair.ply --chair-poses chair_poses.npz "
            "--out fused.npz --report fused.json\n"
            "  python cli.py fuse --imu take.npz --fits fits.npz --out online.npz --report online.json --online --lag 0.1\n"
            "  python cli.py fuse --imu take.npz --fits fits.npz --out fused.npz --report fused.json --offset 1.37",
    "dataset": "python cli.py dataset make --out out/couch-layout --sequences 12 --seed 1\n"
               "  python cli.py dataset build --from motions:out/couch-layout --out out/features\n"
               "  python cli.py dataset build --from cmu --out out/cmu-features --split-seed 3\n"
               "  python cli.py dataset build --from motions:out/couch-layout --from cmu --out out/all-features\n"
               "  python cli.py dataset inspect out/features",
    "train": "python cli.py train posenet --data out/features --out out/train/posenet.safetensors\n"
             "  python cli.py train controlnet --data out/features --out out/train/controlnet.safetensors --epochs 20 "
             "--seed 3\n"
             "  python cli.py train contactnet --data out/features --out /tmp/contactnet.safetensors --small --epochs 2\n"
             "  python cli.py train posenet --data out/features --out out/train/posenet.safetensors "
             "--resume out/train/posenet.safetensors",
    "model": "python cli.py model info out/train/posenet.safetensors\n  python cli.py model info\n"
             "  python cli.py model pack --contactnet out/train/contactnet.safetensors --controlnet "
             "out/train/controlnet.safetensors --posenet out/train/posenet.safetensors --out out/couch.safetensors",
    "synth": "python cli.py synth --chair chair.ply --out out/sit.npz\n"
             "  python cli.py synth --chair chair.ply --contacts \"right_hand=0.1,-0.25,0.45 left_hand=0.1,0.25,0.45\" "
             "--seconds 8 --out out/sit.npz --bvh out/sit.bvh\n"
             "  python cli.py synth --chair scan.obj --chair-pose pose.json --start take.npz "
             "--contacts right_hand=sample --out out/more.npz --seed 3",
    "eval": "python cli.py eval --data out/couch-layout --out out/eval/table3.json\n"
            "  python cli.py eval --chairs stool.ply armchair.obj --out out/eval/chairs.json --seconds 15\n"
            "  python cli.py eval --data out/couch-layout --ckpt out/couch.safetensors --out out/eval/table3.json "
            "--png out/eval/rollouts.png --sequences 10 --seconds 20 --seed 1",
    "extend": "python cli.py extend take.npz --chair chair.ply --contacts \"right_hand=0.1,-0.25,0.45\" --seconds 6 "
              "--out out/take-extended.npz",
    "fill": "python cli.py fill take.npz --from 12.4 --to 14.1 --out out/take-filled.npz\n"
            "  python cli.py fill take.npz --invalid --chair chair.ply --chair-pose pose.json --out out/take-filled.npz",
    "demo": "python cli.py demo\n  python cli.py demo --out /tmp/demo.mcap",
    "batch": "python cli.py batch convert --in takes/ --out out/bvh --to bvh --rig smpl\n"
             "  python cli.py batch fuse --in captures/ --out out/fused --workers 4\n"
             "  python cli.py batch fuse --in captures.txt --out out/fused --engine ray --address 10.0.0.5:6379\n"
             "  python cli.py batch dataset-build --in out/couch-layout --out out/features\n"
             "  python cli.py batch synth-eval --in out/couch-layout --out out/eval --seconds 20",
}


def _formatter(prog: str) -> argparse.HelpFormatter:
    return argparse.RawDescriptionHelpFormatter(prog, max_help_position=32)


def preview_options(p: argparse.ArgumentParser, *, chair: bool) -> None:
    """The view options `preview` and `record --preview` share."""
    p.add_argument("--save", type=Path, metavar="FILE.rrd", help="save the view as a rerun recording (opens with `rerun FILE.rrd`)")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL "
                                                      "(the default without a display)")
    p.add_argument("--fits", metavar="FOLDER|udp://HOST:PORT",
                   help="Kinect SMPL fits as they are made: a folder the fitter writes (BEHAVE layout) or JSON lines over UDP")
    p.add_argument("--fits-offset", type=float, metavar="S", help="kinect time = session time + S (default 0: fits stamped "
                                                                  "with session time)")
    p.add_argument("--lag", type=float, default=0.1, metavar="S", help="the online fusion's fixed lag (default 0.1 s)")
    p.add_argument("--height", type=float, metavar="M", help="the subject's standing height for the SMPL body (default 1.75 m)")
    p.add_argument("--refresh", type=float, metavar="HZ", help="view refreshes per second (default 30)")
    if chair:
        p.add_argument("--chair", type=Path, metavar="MESH", help="the chair mesh (.ply/.obj/.stl/.off, metres)")
        p.add_argument("--chair-pose", type=Path, metavar="P", help="its fitted poses (.npz or .json), averaged; "
                                                                    "without it the mesh is taken as placed in the scene")


def build_parser() -> argparse.ArgumentParser:
    from devices.registry import KINDS

    kinds = ", ".join(KINDS)
    parser = argparse.ArgumentParser(
        prog="cli.py", formatter_class=_formatter,
        description="Live inertial motion capture: device drivers, sessions, replay, calibration, conversion and fusion with Kinect SMPL fits.",
        epilog="examples:\n  " + "\n  ".join(e.splitlines()[0] for e in EXAMPLES.values()),
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log decode errors and link events")
    jobs = parser.add_subparsers(dest="job", metavar="JOB", required=True)

    def job(name: str, help_text: str) -> argparse.ArgumentParser:
        return jobs.add_parser(name, help=help_text, description=help_text, formatter_class=_formatter,
                               epilog="example:\n  " + EXAMPLES[name])

    p = job("devices", "List the serial ports and HID devices present, with the device kinds they match.")
    p.add_argument("--json", action="store_true", help="one JSON object per device instead of a table")

    p = job("decode", "Decode a capture (raw serial bytes, HID report dump, pcap/pcapng of UDP) to JSON lines.")
    p.add_argument("--device", required=True, metavar="KIND", help=f"device kind: {kinds}")
    p.add_argument("file", type=Path, metavar="FILE")
    p.add_argument("--position-unit", choices=("cm", "m", "auto"), help="xsens-mvn: unit of streamed positions (default cm, as the MVN specification says)")
    p.add_argument("--angle-order", choices=("ypr", "yrp"), help="bno08x-rvc: order of the angles in a frame (default ypr, as the datasheet says)")

    p = job("record", "Record one or more devices at once into a crash-safe MCAP session (Ctrl-C ends cleanly).")
    p.add_argument("spec", nargs="+", metavar="KIND@URL",
                   help="a device: KIND@TRANSPORT-URL, e.g. xsens-mvn@udp://0.0.0.0:9763, xbus@serial:///dev/ttyUSB0?baud=921600, "
                        "joycon@hid://057e:2007; add #NAME to name it")
    p.add_argument("--out", required=True, type=Path, metavar="SESSION.mcap")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--subject", metavar="NAME", help="the person recorded")
    p.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="free metadata, repeatable")
    p.add_argument("--chair", metavar="NAME|MESH.ply", help="the chair of the session: a name, or its scanned mesh file")
    p.add_argument("--body", action="append", default=[], metavar="KEY=METRES",
                   help="a body measurement, repeatable (height=1.78, shoe_length=0.28 ...)")
    p.add_argument("--preview", action="store_true", help="show the live preview while recording (see `preview`)")
    preview_options(p, chair=False)

    p = job("preview", "Show devices and fused poses live in rerun: device health, the device skeleton and the SMPL body, "
                       "the online-fused body against the Kinect fits, the chair and the contacts.")
    p.add_argument("source", nargs="+", metavar="SOURCE",
                   help="device specs KIND@URL as for `record` (recorded while shown, into --out), or one session file "
                        "(.mcap) played on its own time base")
    p.add_argument("--out", type=Path, metavar="SESSION.mcap",
                   help="devices: where the session goes (default: a file in the temporary folder, path printed)")
    p.add_argument("--duration", type=float, metavar="S", help="devices: stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="a session file: play at X times real time (default 1; 0: as fast as possible)")
    preview_options(p, chair=True)

    p = job("inspect", "Summarise a session as JSON: devices, samples, rates, duration, gaps, drops, clock offsets, metadata.")
    p.add_argument("session", type=Path, metavar="SESSION.mcap")
    p.add_argument("--check", action="store_true", help="verify every record; exit 1 when the file is corrupt")
    p.add_argument("--report", type=Path, metavar="OUT.html",
                   help="also write a quality report: one self-contained HTML page (plots inlined) of rates, gaps, "
                        "clocks, body data and findings; its numbers go into the JSON under \"report\"")

    p = job("calibrate", "Calibrate the loose trackers of a session from a still N-pose or T-pose and store it in the session.")
    p.add_argument("session", type=Path, metavar="SESSION.mcap")
    p.add_argument("--pose", required=True, choices=("npose", "tpose"), help="the pose held still (N-pose: arms down; T-pose: arms out)")
    p.add_argument("--at", required=True, type=float, metavar="SECONDS", help="session time where the still pose begins")
    p.add_argument("--window", type=float, default=1.0, metavar="SECONDS", help="how long the pose is held (default 1 s)")

    p = job("convert", "Convert between sessions, MVNX, BVH, Motion/AMASS/fit npz, MT Manager exports and CSV, by file extension.")
    p.add_argument("source", type=Path, metavar="IN",
                   help=".mcap session, .mvnx, .bvh, .npz (Motion, AMASS or SMPL fits), a fit folder, or an MT Manager .txt")
    p.add_argument("target", type=Path, metavar="OUT", help=".npz, .mvnx (from a session), .bvh or .csv")
    p.add_argument("--as", dest="as_", choices=("samples", "motion"),
                   help="session to .npz: its decoded samples (default) or a Motion of its trackers / MVN stream")
    p.add_argument("--rig", metavar="smpl|mvn|FILE.bvh",
                   help="to .bvh: the skeleton to write (from .mvnx the default is mvn, MVN's own rig; else smpl)")
    p.add_argument("--skeleton", metavar="height:1.75|mvnx|smpl:PATH",
                   help="the SMPL skeleton of a Motion: from body height, the MVNX segment points, or an SMPL model file")
    p.add_argument("--fps", type=float, metavar="N", help="resample the Motion (slerp for rotations)")
    p.add_argument("--map", metavar="PRESET|FILE.json",
                   help="BVH joint names -> SMPL joints: a preset (xsens, smpl, cmu: whichever CMU release fits the file, "
                        "cmu-motionbuilder, cmu-daz) or a JSON map (default: the preset that fits the joint names)")
    p.add_argument("--euler-order", default="ZXY", metavar="ORDER", help="to an SMPL-rig .bvh: the rotation channel order (default ZXY)")
    p.add_argument("--unit", metavar="cm|m|cmu|SCALE",
                   help="a BVH's length unit: cm, m, cmu (CMU's 1/0.45 inch) or SCALE metres per unit. From a .bvh: the "
                        "input's (default: cmu for the CMU MotionBuilder-friendly release, else cm or m guessed from the "
                        "figure's size, and the Motion's source says so); otherwise: the SMPL-rig .bvh written (default cm); "
                        ".bvh to .bvh: IN:OUT gives both")
    p.add_argument("--height", type=float, metavar="METRES",
                   help="from a .bvh: scale the rig so that its rest figure (head top to the lowest foot point) stands this tall, "
                        "instead of --unit")
    p.add_argument("--first-frame", choices=("auto", "rest", "motion"),
                   help="from a .bvh: frame 0 is the rest pose (left out of the Motion, the rig's T-pose for the alignment) or "
                        "motion; auto (default): rest for the CMU MotionBuilder-friendly release's added T-pose, else motion")
    p.add_argument("--up", choices=("y", "z"), default="y", help="to an SMPL-rig .bvh: up axis (default y)")
    p.add_argument("--device-id", metavar="NAME", help="session to .mvnx or a Motion: which xsens-mvn device (a Motion: instead of the calibrated trackers)")
    p.add_argument("--character", type=int, metavar="N", help="session to .mvnx or a Motion: which MVN character (when the stream has several)")
    p.add_argument("--frame-rate", type=float, metavar="HZ", help="session to .mvnx: the frame rate to state (default: measured)")

    p = job("fuse", "Fuse an inertial sequence with Kinect SMPL fits: time sync, alignment into the scene, "
                    "smoothing (Eq. 1) and foot-slide removal (Eq. 2); writes the fused Motion, a JSON report and PNG plots.")
    p.add_argument("--imu", type=Path, required=True, metavar="X", help="the inertial sequence: session .mcap, .mvnx, .bvh or Motion .npz")
    p.add_argument("--fits", type=Path, required=True, metavar="Y", help="the Kinect SMPL fits: a BEHAVE/COUCH folder or a flat .npz")
    p.add_argument("--out", type=Path, required=True, metavar="Z.npz", help="the fused Motion (scene frame, Kinect clock)")
    p.add_argument("--report", type=Path, required=True, metavar="R.json", help="the report; plots are written beside it")
    p.add_argument("--chair", type=Path, metavar="C.ply", help="the chair mesh (metres): the joints it touches take the Kinect placement")
    p.add_argument("--chair-poses", type=Path, metavar="P", help="the chair's per-frame fitted poses (.npz or .json), averaged over the session")
    p.add_argument("--online", action="store_true", help="the causal fixed-lag smoother instead of the offline optimisation")
    p.add_argument("--lag", type=float, default=0.1, metavar="SECONDS", help="with --online: the fixed lag (default 0.1)")
    p.add_argument("--offset", type=float, metavar="SECONDS", help="kinect_time = imu_time + SECONDS: skip the time estimation")
    p.add_argument("--min-confidence", type=float, metavar="C",
                   help="the time sync's confidence below which fuse stops (default 0.94, calibrated on benchmarks/sync.py)")
    p.add_argument("--skeleton", metavar="SPEC", help="the body: height:1.75, mvnx or smpl:PATH (default: the inertial input's own)")
    p.add_argument("--fps", type=float, metavar="N", help="the output rate (default: the inertial rate)")
    p.add_argument("--full-rotation", action="store_true", help="align the inertial world with a full 3-D rotation, not yaw only")
    p.add_argument("--feet-placed-by-fits", action="store_true",
                   help="place each planted-foot target where the Kinect fits put the body over its contact run, not "
                        "where the inertial pelvis does (for suits whose position wanders from step to step; README)")
    p.add_argument("--weight", action="append", default=[], metavar="NAME=VALUE",
                   help="an objective weight (rotation_data, position_data, foot_contact, rotation_smoothness, acceleration) "
                        "or merge weight (placement, limbs, chair_contact, ...); repeatable; defaults in the README")
    p.add_argument("--no-plots", action="store_true", help="write no PNG plots")

    p = job("replay", "Send a capture or a session through real transports: UDP datagrams, or pseudo-terminal serial ports.")
    p.add_argument("file", type=Path, metavar="FILE", help="a capture (.pcap, .bin, .hidlog) or a session (.mcap)")
    p.add_argument("--device", metavar="KIND", help=f"for a capture: its device kind ({kinds})")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--to", action="append", metavar="udp://HOST:PORT",
                        help="a capture: send its UDP datagrams here; a session: DEVICE=udp://HOST:PORT, repeatable "
                             "(default: 127.0.0.1 at the port each device was recorded on)")
    target.add_argument("--pty", action="store_true", help="a serial capture: open a pseudo-terminal pair and stream into it")
    p.add_argument("--link", type=Path, help="with --pty: also make this stable symlink to the pty (like /dev/serial/by-id); "
                                             "for a session: a folder that gets one link per serial device, named after it")
    p.add_argument("--speed", type=float, default=1.0, help="time scale: 2 = twice as fast, 0 = as fast as possible (default 1)")

    p = job("dataset", "The COUCH training data: build the networks' features from laid-out sequences or the CMU clips, "
                       "or inspect a dataset folder or a built one.")
    steps = p.add_subparsers(dest="dataset_command", metavar="STEP", required=True)
    q = steps.add_parser("make", formatter_class=_formatter,
                         help="procedural human-chair interactions written into the dataset layout",
                         description="Generate N procedural interactions (sim.interactions: the six types of the "
                                     "supplementary's table 1 in its shares, each at least once from N = 6) on random "
                                     "parametric chairs, and write them with a train/test split into OUT.")
    q.add_argument("--out", required=True, type=Path, metavar="DIR", help="the dataset folder to write")
    q.add_argument("--sequences", required=True, type=int, metavar="N", help="how many sequences")
    q.add_argument("--seed", type=int, default=0, metavar="S", help="reproduces the sequences and the split (default 0)")
    q.add_argument("--prefix", default="", metavar="P",
                   help="put before every sequence name, so that makes of several seeds can be built together")
    q.add_argument("--chairs", metavar="KINDS",
                   help="comma-separated chair kinds to draw from: stool, chair, armchair (default all three, in "
                        "sim.chairs' shares 1:2:1)")
    q = steps.add_parser("build", formatter_class=_formatter,
                         help="per sequence the PoseNet and ControlNet inputs, train-split statistics and a manifest",
                         description="Compute every sequence's PoseNet input blocks, ControlNet input and labels "
                                     "(OUT/<name>.npz), the train split's mean and std (OUT/stats.npz) and "
                                     "OUT/manifest.json.")
    q.add_argument("--from", dest="from_", required=True, action="append",
                   metavar="motions:DIR|couch:DIR|motiondata:DIR|cmu",
                   help="(repeatable: one OUT from several sources) motions:DIR a dataset folder (per sequence motion.npz, chair.ply, meta.json; split.json); "
                        "couch:DIR the COUCH dataset in its published layout; motiondata:DIR Unity MotionData clips "
                        "(*.asset) with chair meshes beside them; cmu: ../shared/data/real/cmu's 14_27 and 07_01 "
                        "with a generated stool")
    q.add_argument("--out", required=True, type=Path, metavar="OUT", help="the folder the features go to")
    q.add_argument("--split-seed", type=int, metavar="S",
                   help="draw a new train/test split with this seed instead of DIR's split.json (cmu: default 0)")
    q.add_argument("--phases", choices=("starke", "ramp"), default="starke",
                   help="the hands' local phases: starke (the paper's 2-D phase, default) or ramp (the published code's)")
    q = steps.add_parser("inspect", formatter_class=_formatter, help="counts, minutes, feature sizes and a PNG",
                         description="Summarise a dataset folder or a built OUT as JSON and draw a few sequences "
                                     "with their chairs from above and from the side.")
    q.add_argument("dir", type=Path, metavar="DIR", help="a built OUT (manifest.json) or a dataset folder")
    q.add_argument("--png", type=Path, metavar="FILE.png", help="where the plot goes (default DIR/inspect.png)")

    p = job("train", "Train one COUCH network on a built features folder (`dataset build`): Adam with the paper's "
                     "rates and schedules, a checkpoint after every epoch, a JSON log and a loss curve beside it.")
    p.add_argument("network", choices=("contactnet", "controlnet", "posenet"), help="the network to train")
    p.add_argument("--data", required=True, type=Path, metavar="DIR", help="a folder built by `dataset build`")
    p.add_argument("--out", required=True, type=Path, metavar="CKPT",
                   help="the checkpoint (.safetensors), rewritten after every epoch; CKPT's name with .log.json "
                        "and .loss.png beside it")
    p.add_argument("--epochs", type=int, metavar="N", help="epochs to train (default 150, the paper's)")
    p.add_argument("--device", choices=("cpu", "cuda"), help="default: cuda when torch sees one, else cpu")
    p.add_argument("--resume", type=Path, metavar="CKPT",
                   help="continue the run that wrote CKPT (its config, settings and seed; on CPU bit for bit)")
    p.add_argument("--init", type=Path, metavar="CKPT",
                   help="fine-tune: a new run (its own --epochs, --lr, --seed) from the weights of CKPT's network; "
                        "the sizes and the input normalisation are CKPT's (a --preset must match them); DIR may hold "
                        "other data")
    p.add_argument("--seed", type=int, metavar="S", help="initial weights, shuffling, dropout and sampling (default 0)")
    p.add_argument("--preset", choices=("paper", "published-code", "compact"),
                   help="the network sizes: the paper's (default), the published code's (with its ramp phases) or "
                        "compact (the paper's structure sized for a CPU, the shipped model's: ControlNet's LSTM 256, "
                        "PoseNet 3.1 of 16.4 million parameters)")
    p.add_argument("--lr", type=float, metavar="RATE",
                   help="initial Adam learning rate (default the paper's: ContactNet and ControlNet 1e-3, PoseNet 1e-4)")
    p.add_argument("--phases", choices=("starke", "ramp"), help="override the preset's local phases (must match DIR)")
    p.add_argument("--small", action="store_true",
                   help="a tiny network (layers a few units wide) for smoke runs in seconds: not a model to use")
    p.add_argument("--stop-after", type=int, metavar="N", help="stop after N epochs of this call (resumable)")
    p.add_argument("--threads", type=int, metavar="N", help="torch CPU threads (default torch's: the cores)")

    p = job("model", "The COUCH networks' checkpoints: what one holds; one file from several runs.")
    steps = p.add_subparsers(dest="model_command", metavar="STEP", required=True)
    q = steps.add_parser("info", formatter_class=_formatter,
                         help="a checkpoint's networks, layers, sizes, layout version and training as JSON",
                         description="Print as JSON, per network of CKPT, its layers (name, in and out sizes, "
                                     "activation), latent size, LSTM layers and hidden size, experts and parameter "
                                     "count, and the feature layout version, training data, epochs and time. "
                                     "Without CKPT: the shipped model (jobs.model.SHIPPED_MODEL).")
    q.add_argument("ckpt", nargs="?", type=Path, metavar="CKPT", help="a checkpoint (default: the shipped model)")
    q = steps.add_parser("pack", formatter_class=_formatter,
                         help="one file from the networks of several training runs (how the shipped model is made)",
                         description="Write each given network's weights and normalisation into OUT, without "
                                     "optimiser or RNG state, recording per network the run it came from (its "
                                     "epochs, losses, settings, data and checkpoint sha256).")
    for name in ("contactnet", "controlnet", "posenet"):
        q.add_argument(f"--{name}", type=Path, metavar="CKPT", help=f"the {name} run's checkpoint (`train {name}`)")
    q.add_argument("--out", required=True, type=Path, metavar="OUT", help="the file to write")
    q.add_argument("--dtype", choices=("float16", "float32"), default="float16",
                   help="storage of the weights (default float16; the statistics stay float32)")

    def chair_options(p) -> None:
        p.add_argument("--chair", required=True, type=Path, metavar="MESH",
                       help="the chair: a triangle mesh in metres, z up, floor at its lowest point (.ply, .obj, ...)")
        p.add_argument("--chair-frame", choices=("estimate", "mesh"), default="estimate",
                       help="the chair frame: estimated from the geometry (default) or the mesh's own coordinates")
        p.add_argument("--chair-pose", type=Path, metavar="POSE",
                       help="the chair's pose in the scene (.json or .npz, mesh -> scene; default: the mesh's coordinates)")
        p.add_argument("--contacts", action="append", metavar="\"right_hand=x,y,z left_hand=x,y,z\"",
                       help="a goal's hand contacts in the scene frame (m); HAND=sample lets ContactNet propose it, a "
                            "hand left out has none; repeat for a series (default: both hands sampled)")
        p.add_argument("--seconds", type=float, metavar="S", help="seconds to synthesize at 30 fps (default 10)")
        p.add_argument("--out", required=True, type=Path, metavar="OUT.npz", help="the Motion written")
        p.add_argument("--bvh", type=Path, metavar="OUT.bvh", help="also write the frames on the SMPL rig as BVH")
        p.add_argument("--ckpt", type=Path, metavar="CKPT",
                       help="a checkpoint of the three networks (default: the shipped model)")
        p.add_argument("--seed", type=int, default=0, help="ContactNet's draws (default 0)")
        p.add_argument("--no-ik", action="store_true",
                       help="write the networks' frames without the post-processing IK (pelvis, feet, hands)")

    p = job("synth", "Synthesize a person going to a chair, sitting and reaching chosen hand contacts with the COUCH "
                     "networks, from a standing pose 2 m in front of the chair or from a recording's last frame.")
    chair_options(p)
    p.add_argument("--start", type=Path, metavar="MOTION",
                   help="start from this recording's last frame (any body file `convert` reads; default: standing)")

    p = job("extend", "Continue a recording from its last frame toward new chair contacts with the COUCH networks; the "
                      "recorded frames are written back bit for bit, the new ones after them at the recording's rate.")
    p.add_argument("motion", type=Path, metavar="MOTION", help="the recording (any body file `convert` reads)")
    chair_options(p)

    p = job("fill", "Replace the frames of a recording between two times, or every run of invalid frames, by COUCH "
                    "synthesis that leaves the frame before and arrives at the frame after (every joint within 2 cm "
                    "and 5 deg); every other frame is written back bit for bit.")
    p.add_argument("motion", type=Path, metavar="MOTION", help="the recording (any body file `convert` reads)")
    p.add_argument("--from", dest="from_", type=float, metavar="T0", help="the gap's first time (s, the take's clock)")
    p.add_argument("--to", type=float, metavar="T1", help="the gap's last time (s): frames with T0 <= time <= T1 are replaced")
    p.add_argument("--invalid", action="store_true",
                   help="fill every run of invalid frames instead, each from the valid frame before it to the one after")
    p.add_argument("--chair", type=Path, metavar="MESH",
                   help="the chair in the scene (a triangle mesh in metres, z up; default: none, an empty room)")
    p.add_argument("--chair-frame", choices=("estimate", "mesh"), default="estimate",
                   help="the chair frame: estimated from the geometry (default) or the mesh's own coordinates")
    p.add_argument("--chair-pose", type=Path, metavar="POSE",
                   help="the chair's pose in the scene (.json or .npz, mesh -> scene; default: the mesh's coordinates)")
    p.add_argument("--out", required=True, type=Path, metavar="OUT.npz", help="the Motion written")
    p.add_argument("--ckpt", type=Path, metavar="CKPT", help="a checkpoint of the networks (default: the shipped model)")
    p.add_argument("--no-ik", action="store_true",
                   help="bridge with the networks' frames without the post-processing IK (pelvis, feet, hands)")

    p = job("eval", "The COUCH evaluation (the supplementary's table 3) on a dataset folder's test split: COUCH "
                    "against PoseNet and PoseNet+, foot skating, penetration and distance to contact, beside the "
                    "paper's numbers; JSON results and a PNG of example rollouts.")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", type=Path, metavar="DIR",
                        help="a dataset folder (per sequence motion.npz, chair.ply, meta.json; split.json): its test split")
    source.add_argument("--chairs", type=Path, nargs="+", metavar="MESH",
                        help="chair meshes (as for synth --chair) instead: per chair a standing start 2 m in front of it, "
                             "both hands to the seat, no recorded row")
    p.add_argument("--chair-frame", choices=("estimate", "mesh"), default="estimate",
                   help="with --chairs: as for synth (default estimate)")
    p.add_argument("--ckpt", type=Path, metavar="CKPT", help="a checkpoint of the networks (default: the shipped model)")
    p.add_argument("--out", required=True, type=Path, metavar="RESULTS.json", help="the results")
    p.add_argument("--png", type=Path, metavar="FILE.png", help="the example rollouts (default: RESULTS.png beside --out)")
    p.add_argument("--sequences", type=int, metavar="N", help="evaluate at most the first N usable test sequences")
    p.add_argument("--seconds", type=float, metavar="S", help="seconds per attempt at 30 fps (default 20)")
    p.add_argument("--seed", type=int, default=0, help="the requests' seed (default 0)")

    p = job("batch", "Run convert, fuse, dataset-build (features per sequence) or synth-eval (table 3 per sequence) "
                     "on every input of a folder or list, one task per input, on a process pool or a Ray cluster; "
                     "outputs written atomically and skipped when up to date (OUT/batch_manifest.json), a summary "
                     "in OUT/batch_summary.json.")
    batch_jobs = p.add_subparsers(dest="batch_job", metavar="JOB", required=True)

    def batch_job(name: str, help_text: str) -> argparse.ArgumentParser:
        examples = [line.strip() for line in EXAMPLES["batch"].splitlines() if f"batch {name} " in line]
        q = batch_jobs.add_parser(name, help=help_text, description=help_text, formatter_class=_formatter,
                                  epilog="example:\n  " + "\n  ".join(examples))
        q.add_argument("--in", dest="in_", required=True, type=Path, metavar="DIR|LIST.txt",
                       help="a folder (its inputs, sorted) or a file listing one input per line (# comments)")
        q.add_argument("--out", required=True, type=Path, metavar="DIR", help="the folder the outputs go to")
        q.add_argument("--engine", choices=("local", "ray"), default="local",
                       help="local: a process pool (default); ray: Ray, a local cluster or --address's (pip install ray)")
        q.add_argument("--address", metavar="HOST:PORT", help="with --engine ray: an existing cluster's head node")
        q.add_argument("--workers", type=int, metavar="N", help="tasks at once (default: the CPU count)")
        q.add_argument("--retries", type=int, default=1, metavar="K",
                       help="runs again a task that failed or whose worker died, K more times (default 1)")
        return q

    q = batch_job("convert", "Convert every file `convert` reads (.mcap, .mvnx, .bvh, .npz, .asset, MT Manager .txt) "
                             "to OUT/<name>.<to>, as `convert IN OUT` does.")
    q.add_argument("--to", required=True, choices=("bvh", "npz", "csv"), help="the output format")
    q.add_argument("--rig", metavar="smpl|mvn|FILE.bvh", help="as for convert")
    q.add_argument("--skeleton", metavar="height:1.75|mvnx|smpl:PATH", help="as for convert")
    q.add_argument("--fps", type=float, metavar="N", help="as for convert")
    q.add_argument("--map", metavar="PRESET|FILE.json", help="as for convert")
    q.add_argument("--euler-order", default="ZXY", metavar="ORDER", help="as for convert (default ZXY)")
    q.add_argument("--unit", metavar="cm|m|cmu|SCALE", help="as for convert")
    q.add_argument("--height", type=float, metavar="METRES", help="as for convert")
    q.add_argument("--first-frame", choices=("auto", "rest", "motion"), help="as for convert")
    q.add_argument("--up", choices=("y", "z"), default="y", help="as for convert (default y)")
    q.add_argument("--as", dest="as_", choices=("samples", "motion"), help="as for convert")
    q.add_argument("--device-id", metavar="NAME", help="as for convert")
    q.add_argument("--character", type=int, metavar="N", help="as for convert")

    q = batch_job("fuse", "Fuse every capture folder of --in (session.mcap or inertial.npz/.mvnx/.bvh; kinect_fits.npz "
                          "or fits/; optional chair.ply, chair_poses.npz) into OUT/<folder>/fused.npz, "
                          "fuse_report.json and plots, as `fuse` does.")
    q.add_argument("--online", action="store_true", help="as for fuse")
    q.add_argument("--lag", type=float, default=0.1, metavar="SECONDS", help="as for fuse (default 0.1)")
    q.add_argument("--offset", type=float, metavar="SECONDS", help="as for fuse: the same offset for every capture")
    q.add_argument("--min-confidence", type=float, metavar="C", help="as for fuse")
    q.add_argument("--skeleton", metavar="SPEC", help="as for fuse")
    q.add_argument("--fps", type=float, metavar="N", help="as for fuse")
    q.add_argument("--full-rotation", action="store_true", help="as for fuse")
    q.add_argument("--feet-placed-by-fits", action="store_true", help="as for fuse")
    q.add_argument("--weight", action="append", default=[], metavar="NAME=VALUE", help="as for fuse, repeatable")
    q.add_argument("--no-plots", action="store_true", help="as for fuse")

    q = batch_job("dataset-build", "The features of every sequence of a dataset folder's split (OUT/<name>.npz), "
                                   "then OUT/stats.npz and OUT/manifest.json, as `dataset build --from motions:DIR`.")
    q.add_argument("--split-seed", type=int, metavar="S", help="as for dataset build")
    q.add_argument("--phases", choices=("starke", "ramp"), default="starke", help="as for dataset build")

    q = batch_job("synth-eval", "Table 3 per sequence of a dataset folder's test split (OUT/<name>.json), then "
                                "OUT/results.json and OUT/table3.md pooled over them, as `eval` does.")
    q.add_argument("--ckpt", type=Path, metavar="CKPT", help="as for eval (default: the shipped model)")
    q.add_argument("--seconds", type=float, metavar="S", help="as for eval (default 20)")
    q.add_argument("--seed", type=int, default=0, help="as for eval (default 0)")

    p = job("demo", "Replay every shipped device stream through its real transport, record them at once into a session, "
                    "inspect it; then fuse a simulated human-chair capture (out/demo-fusion) and score it against its truth.")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "demo-session.mcap", help="where the session goes (default out/demo-session.mcap)")
    p.set_defaults(streams=SHIPPED_STREAMS)
    return parser


# job name -> its module in jobs/ (imported when run, so that `--help` and light jobs load little)
JOBS = {name: f"jobs.{name}" for name in ("devices", "decode", "record", "preview", "inspect", "calibrate", "convert",
                                          "fuse", "replay", "dataset", "train", "model",
                                          "synth", "extend", "fill", "eval", "demo", "batch")}


def run_job(args: argparse.Namespace) -> int:
    return importlib.import_module(JOBS[args.job]).run(args)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return run_job(args)
    except (InputError, UsageError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except DeviceError as error:
        print(f"device error: {error}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # `decode ... | head` closes stdout early: not an error
        return 0
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
