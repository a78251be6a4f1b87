"""`--view`: a live 3-D view and plots of a session in Rerun's viewer (the ``rerun-sdk`` wheel
ships the viewer and its web version; nothing is downloaded at run time).

What is shown (entity paths):

- ``world/r<i>/<body>``: each arm's links, with its MuJoCo geoms (capsules, spheres, boxes)
  logged once and the body transforms every frame; ``world/object``, ``world/table``;
- ``world/thimble/<name>``: each thimble's platform at the operator's fingertip, tilted by its
  applied (α, β) and lifted by d, coloured by the measured finger force;
- ``world/operator/<finger>``: the operator's fingertips;
- ``plots/force/<name>`` (FSR force [N]), ``plots/pose/<name>/{alpha,beta,d}``,
  ``plots/internal_force`` (the pads' mean squeeze [N]).

The session never knows: :class:`LiveViewRecorder` wraps the session's recorder (or stands
in for none) and turns what the session records into Rerun log calls, at ``hz`` of session
time. The viewer is the wheel's ``rerun --serve-web`` in its own process, bound to 127.0.0.1:
the web viewer at ``http://127.0.0.1:<web_port>`` (the session prints the address to open),
its data on a gRPC port beside it; it stops with the session.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876


def viewer_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The address that opens the web viewer on this session's data."""
    return f"http://{host}:{web_port}/?url=rerun%2Bhttp://{host}:{grpc_port}/proxy"


def blueprint() -> Any:
    """The layout: the 3-D team on the left, the finger forces, the thimbles' poses and the
    internal force plotted on the right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                name="team, object and thimbles", origin="world",
                eye_controls=rrb.EyeControls3D(position=[1.6, -1.3, 1.3],
                                               look_target=[0.2, 0.0, 0.45],
                                               eye_up=[0.0, 0.0, 1.0])),
            rrb.Vertical(
                rrb.TimeSeriesView(name="finger force [N]", origin="plots/force"),
                rrb.TimeSeriesView(name="thimble pose [rad, m]", origin="plots/pose"),
                rrb.TimeSeriesView(name="internal force [N]", origin="plots/internal_force"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


class LiveView:
    """A Rerun recording stream served to a web viewer on loopback, fed with the team's state."""

    def __init__(self, team: Any, *, web_port: int = DEFAULT_WEB_PORT,
                 grpc_port: int = DEFAULT_GRPC_PORT, hz: float = 25.0,
                 application: str = "thimble-host") -> None:
        import rerun as rr

        self.rr = rr
        self._viewer = _start_viewer(web_port, grpc_port)  # the wheel's own `rerun` binary
        self.rec = rr.RecordingStream(application)
        self.rec.connect_grpc(f"rerun+http://127.0.0.1:{grpc_port}/proxy",
                              default_blueprint=blueprint())
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.url = viewer_url(web_port, grpc_port)
        self.dt = 1.0 / hz
        self._next = -math.inf
        self.model: Any = getattr(team, "model", None)  # mujoco.MjModel (None: no MuJoCo team)
        self.data: Any = getattr(team, "data", None)
        self._names: list[tuple[int, str]] = []
        self._tips: np.ndarray | None = None
        self._tip_names: list[str] = []
        self._thimble: dict[str, dict[str, float]] = {}
        if self.model is not None:
            self._static_geoms()

    # ---------------------------------------------------------------- static scene
    def _path(self, body: int) -> str:
        name = self.model.body(body).name or f"body{body}"
        if body == 0:
            return "world/table"
        robot, _, part = name.partition("_")
        return f"world/{robot}/{part}" if part else f"world/{name}"

    def _static_geoms(self) -> None:
        import mujoco

        rr, m = self.rr, self.model
        T = mujoco.mjtGeom
        self._names = [(i, self._path(i)) for i in range(1, m.nbody)]
        for g in range(m.ngeom):
            kind, body = int(m.geom_type[g]), int(m.geom_bodyid[g])
            if kind == int(T.mjGEOM_PLANE):
                continue
            path = f"{self._path(body)}/geom{g}"
            s, rgba = m.geom_size[g], m.geom_rgba[g]
            color = [int(255 * c) for c in rgba[:3]] + [255]
            q = m.geom_quat[g]  # relative to the body (w, x, y, z)
            rot = rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]])
            pos = m.geom_pos[g].tolist()
            if body == 0:  # world geoms (the table) sit at their world pose
                pos = self.data.geom_xpos[g].tolist()
            if kind == int(T.mjGEOM_BOX):
                arch = rr.Boxes3D(centers=[pos], half_sizes=[s.tolist()], rotations=[rot],
                                  colors=[color], fill_mode="solid")
            elif kind == int(T.mjGEOM_SPHERE):
                arch = rr.Ellipsoids3D(centers=[pos], half_sizes=[[s[0]] * 3], colors=[color],
                                       fill_mode="solid")
            elif kind in (int(T.mjGEOM_CAPSULE), int(T.mjGEOM_CYLINDER)):
                # a Rerun capsule runs along +z from its origin: start it at -half length
                half = float(s[1])
                mat = np.zeros(9)
                mujoco.mju_quat2Mat(mat, q)
                start = (np.asarray(pos) - half * mat.reshape(3, 3)[:, 2]).tolist()
                arch = rr.Capsules3D(lengths=[2 * half], radii=[float(s[0])],
                                     translations=[start], quaternions=[rot], colors=[color])
            else:
                continue
            self.rec.log(path, arch, static=True)

    # ---------------------------------------------------------------- per frame
    def frame(self, t: float) -> None:
        """Log the team's bodies, the object, the fingertips and the thimbles at time t [s]."""
        rr, rec = self.rr, self.rec
        rec.set_time("session", duration=t)
        if self.data is not None:
            d = self.data
            for i, path in self._names:
                q = d.xquat[i]
                rec.log(path, rr.Transform3D(translation=d.xpos[i].tolist(),
                                             quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3],
                                                                            q[0]])))
        if self._tips is not None:
            rec.log("world/operator", rr.Points3D(self._tips, radii=0.008,
                                                  labels=self._tip_names,
                                                  colors=[[240, 200, 40]]))
        for k, (name, st) in enumerate(sorted(self._thimble.items())):
            if self._tips is not None and name in self._tip_names:
                base = self._tips[self._tip_names.index(name)]
            else:
                base = np.array([0.3, -0.1 + 0.2 * k, 0.05])
            a, b, dd = st.get("alpha", 0.0), st.get("beta", 0.0), st.get("d", 0.0)
            cr, sr, cp, sp = math.cos(a / 2), math.sin(a / 2), math.cos(b / 2), math.sin(b / 2)
            quat = [sr * cp, cr * sp, -sr * sp, cr * cp]  # roll α about x, then pitch β about y
            f = st.get("force", 0.0)
            heat = max(0.0, min(1.0, f / 4.0))
            rec.log(f"world/thimble/{name}", rr.Boxes3D(
                centers=[(base + [0.0, 0.0, 0.02 + dd]).tolist()],
                half_sizes=[[0.012, 0.012, 0.002]], rotations=[rr.Quaternion(xyzw=quat)],
                colors=[[int(80 + 175 * heat), int(160 - 120 * heat), 200]],
                labels=[f"{name} {f:.2f} N"], fill_mode="solid"))

    # ---------------------------------------------------------------- the recorder tap
    def on_record(self, channel: str, t: float, msg: Any) -> None:
        rr, rec = self.rr, self.rec
        if channel == "/robots/state":
            if t >= self._next:
                self._next = t + self.dt * 0.999
                self.frame(t)
        elif channel.startswith("/thimble/") and channel.endswith("/state"):
            name = channel.split("/")[2]
            m = msg if isinstance(msg, dict) else {}
            st = {k: float(m[k]) for k in ("force", "alpha", "beta", "d")
                  if isinstance(m.get(k), int | float) and math.isfinite(m[k])}
            self._thimble[name] = st
            rec.set_time("session", duration=t)
            if "force" in st:
                rec.log(f"plots/force/{name}", rr.Scalars(st["force"]))
            for k in ("alpha", "beta", "d"):
                if k in st:
                    rec.log(f"plots/pose/{name}/{k}", rr.Scalars(st[k]))
        elif channel == "/subtask/state" and isinstance(msg, dict):
            sq = msg.get("squeeze_mean")
            if isinstance(sq, int | float) and math.isfinite(sq) and t >= self._next - self.dt:
                rec.set_time("session", duration=t)
                rec.log("plots/internal_force", rr.Scalars(float(sq)))
        elif channel == "/operator":
            tips = getattr(msg, "fingertips", None)
            if tips is not None:
                self._tips = np.asarray(tips, float)
                self._tip_names = list(getattr(msg, "fingertip_names", ()))

    def close(self) -> None:
        """Flush, then stop the viewer process."""
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as exc:  # noqa: BLE001 - closing a viewer must not fail a session
            log.debug("live view: flush/disconnect at close failed: %s", exc)
        _stop(self._viewer)

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _start_viewer(web_port: int, grpc_port: int, timeout: float = 30.0) -> Any:
    """``rerun --serve-web`` bound to 127.0.0.1 (the SDK's in-process server would listen on
    every interface); returns the process once both ports accept connections."""
    import socket
    import subprocess
    import time
    from pathlib import Path

    # the binary itself (the `rerun` script on PATH is a Python wrapper that would outlive a
    # terminate() as an orphaned child)
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun")
    if not exe.is_file():
        raise ImportError(f"the viewer binary of rerun-sdk is not at {exe}")
    proc = subprocess.Popen(
        [str(exe), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
         "--web-viewer-port", str(web_port), "--server-memory-limit", "512MB"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + timeout
    pending = {web_port, grpc_port}
    while pending and time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
            raise OSError(f"the viewer exited ({proc.returncode}): {err[-300:]}")
        for port in list(pending):
            with socket.socket() as s:
                s.settimeout(0.2)
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    pending.discard(port)
        time.sleep(0.1)
    if pending:
        _stop(proc)
        raise OSError(f"the viewer did not listen on 127.0.0.1:{sorted(pending)} within "
                      f"{timeout:g} s")
    return proc


def _stop(proc: Any) -> None:
    """SIGTERM, then SIGKILL after 5 s (the viewer is in the session's process group, so a
    signal to the whole group, e.g. Ctrl-C, reaches it too)."""
    import subprocess

    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


class LiveViewRecorder:
    """The session's recorder (or None) with a :class:`LiveView` tapping every write."""

    def __init__(self, recorder: Any, view: LiveView) -> None:
        self._rec = recorder
        self.view = view
        self.spent_s = 0.0  #: wall time the view took of the recording calls [s]

    def write(self, channel: str, t: float, message: Any) -> None:
        if self._rec is not None:
            self._rec.write(channel, t, message)
        t0 = time.perf_counter()
        try:
            self.view.on_record(channel, t, message)
        except Exception as exc:  # noqa: BLE001 - the view must never stop the session
            log.debug("live view: %s on %s skipped", exc, channel)
        self.spent_s += time.perf_counter() - t0

    def write_operator(self, sample: Any, t: float | None = None) -> None:
        if self._rec is not None:
            self._rec.write_operator(sample, t)
        t0 = time.perf_counter()
        self.view.on_record("/operator", sample.receipt_time if t is None else t, sample)
        self.spent_s += time.perf_counter() - t0

    @property
    def counts(self) -> dict[str, int]:
        return {} if self._rec is None else dict(self._rec.counts)

    def __getattr__(self, name: str) -> Any:
        if self._rec is None:
            raise AttributeError(name)
        return getattr(self._rec, name)
