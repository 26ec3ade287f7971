"""Frame sources of the stream benchmarks (pipeline, memory): the two-arm scene or a dataset procedure."""

from __future__ import annotations


def scene_stream(width: int, height: int):
    """``(camera, instruments, kinematics, log)`` of the two-arm scene for the stream benchmarks; ``log``
    is a kinematics log that gives every frame the scene's kinematics."""
    from tipseg.data.kinematics import ArmKinematics, FrameKinematics
    from tipseg.instruments.scene import two_arm_scene

    camera, camera_pose, arms = two_arm_scene(width, height)
    instruments = {f"type{i}": m for i, (m, _, _) in enumerate(arms)}
    kin = FrameKinematics(0.0, camera_pose, {f"psm{i + 1}": ArmKinematics(f"psm{i + 1}", f"type{i}", poses, jaw, 0.0)
                                             for i, (_, poses, jaw) in enumerate(arms)})

    class _Log:
        def match(self, t, tol, where=None, mode="nearest"):
            return kin

    return camera, instruments, kin, _Log()


def procedure_stream(dataset: str, procedure: str, width: int, height: int, n: int):
    """``(camera, instruments, frames, log)``: the first ``n`` frames of a dataset procedure, each resized to
    ``width`` x ``height`` with the camera scaled to match, and a log giving each frame its own kinematics."""
    import cv2

    from tipseg.data import read_dataset
    from tipseg.errors import TipsegError
    from tipseg.geometry import PinholeCamera
    from tipseg.instruments import load_instrument

    ds = read_dataset(dataset)
    if procedure not in ds.procedures:
        raise TipsegError(f"no procedure {procedure!r} in {dataset} (it has {', '.join(ds.procedures)})")
    proc = ds.procedures[procedure]
    cam0 = proc.camera_left
    camera = PinholeCamera(cam0.fx * width / cam0.width, cam0.fy * height / cam0.height,
                           cam0.cx * width / cam0.width, cam0.cy * height / cam0.height, width, height)
    frames, kin = [], {}
    for i in range(min(n, len(proc.frames))):
        f = proc.load_frame(i, load_right=False)
        frames.append((0.1 * i, cv2.resize(f.left, (width, height), interpolation=cv2.INTER_LINEAR)))
        kin[i] = f.kinematics

    class _Log:
        def match(self, t, tol, where=None, mode="nearest"):
            return kin[round(t / 0.1)]

    return camera, {t: load_instrument(spec, ds.root) for t, spec in ds.instruments.items()}, frames, _Log()
