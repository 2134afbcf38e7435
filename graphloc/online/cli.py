"""``graphloc serve`` and ``graphloc replay``: thin wrappers over app.create_app + app.serve_app and replay.replay."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

app = typer.Typer(add_completion=False, no_args_is_help=True, help="the online localization daemon")
console = Console()
err = Console(stderr=True)


def _fail(msg: str, code: int = 2) -> None:
    from rich.markup import escape

    err.print(f"[bold red]error:[/] {escape(msg)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def _sensor_list(sensors: Optional[str]) -> Optional[list[str]]:
    return [x.strip() for x in sensors.split(",") if x.strip()] if sensors else None


def config_with_log_mounts(cfg, online, log: Path, sensors: list[str], state_dir: Path) -> Path:
    """The daemon's config with the mounts it leaves open taken from ``log``'s /tf_static, written whole to
    ``state_dir/config.resolved.yaml`` (the worker process loads its config from a file).

    Why a log: a stream carries no /tf_static before its first sensor message, while the frontends are
    built at start; a bag recorded on the same vehicle holds the same mounts. Precedence as in batch:
    a field the config names > the log > the section's default (warned)."""
    import yaml

    from ..optimise_run import kinds_in, log_extrinsics
    from ..run_outputs import config_yaml
    from .journal import StateLock

    frames: dict[str, str] = {}
    kinds_in(log, cfg, frames=frames)
    cfg, _ = log_extrinsics(log, cfg, list(sensors), frames, console=err, err_console=err)
    StateLock(state_dir).release()  # a folder another daemon holds (StateLocked) keeps its resolved config
    path = state_dir / "config.resolved.yaml"
    body = config_yaml(cfg, header=f"graphloc serve: the config with the sensor mounts of {log.name}'s /tf_static")
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(body + yaml.safe_dump({"online": online.model_dump(mode="json")}, sort_keys=False))
    os.replace(tmp, path)
    return path


@app.command("serve")
def serve_cmd(
    port: int = typer.Option(8765, "--port", "-p", help="TCP port"),
    host: str = typer.Option("127.0.0.1", "--host", help="bind address; anything but loopback needs --token"),
    prior: Optional[Path] = typer.Option(None, "--prior", help="building prior (graphloc-prior ingest): datum, page"),
    map_dir: Optional[Path] = typer.Option(None, "--map", help="saved map (graphloc optimise output): localization mode"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="graphloc YAML, with an optional online: section"),
    sensors: Optional[str] = typer.Option(
        None, help="comma list of sensors to fuse (default: the config's online.sensors, lidar,odom,imu,gnss)"),
    state_dir: Path = typer.Option(Path("out/daemon"), "--state", help="journal folder (resume after a restart)"),
    token: Optional[str] = typer.Option(None, "--token", envvar="GRAPHLOC_TOKEN", help="shared secret (>= 16 chars)"),
    log_level: str = typer.Option("warning", help="uvicorn log level"),
    foxglove_port: Optional[int] = typer.Option(
        None, "--foxglove-port", help="also serve a Foxglove WebSocket view on this port (docs/foxglove.md)"),
    foxglove_host: str = typer.Option("127.0.0.1", "--foxglove-host",
                                      help="the Foxglove view's bind address; anything but loopback needs --token"),
    log_format: str = typer.Option("text", "--log-format", help="the daemon's event log on stderr: text, or json "
                                   "(one JSON object a line, with the message sequence numbers; uvicorn's too)"),
    mounts: Optional[Path] = typer.Option(
        None, "--mounts", help="a log recorded on this vehicle (rosbag/MCAP): the sensor mounts the config leaves "
        "open are read from its /tf_static, as `graphloc optimise` reads its log's; the resolved config is "
        "written to STATE/config.resolved.yaml and served"),
) -> None:
    """Serve sensor fusion: WebSocket /ws for frames, /health /pose /metrics /map and the live page at /."""
    from ..config import ConfigError
    from ..config.online import load_daemon_config
    from ..core.rejections import LogReadError
    from .app import create_app, serve_app
    from .server import DaemonSettings

    for p, what in ((prior, "prior"), (map_dir, "map"), (config, "config"), (mounts, "mounts log")):
        if p is not None and not p.exists():
            _fail(f"{p}: {what} not found")
    try:
        cfg, online = load_daemon_config(config)
        if mounts is not None:
            config = config_with_log_mounts(cfg, online, mounts, _sensor_list(sensors) or online.sensors, state_dir)
    except (ConfigError, LogReadError, ValueError) as exc:  # StateLocked is a ValueError
        _fail(str(exc))
    s = DaemonSettings(host=host, port=port, token=token, config=str(config) if config else None,
                       prior=str(prior) if prior else None, map=str(map_dir) if map_dir else None,
                       state_dir=str(state_dir),
                       sensors=_sensor_list(sensors),
                       foxglove_port=foxglove_port, foxglove_host=foxglove_host, log_format=log_format)
    try:
        s.check()  # the port's range, a token off loopback
        # the Daemon takes the state folder's lock here: a second daemon on one --state stops now, with the
        # first's pid, before it prints that it serves or touches the journal
        web = create_app(s)
    except (LogReadError, ValueError, OSError) as exc:
        _fail(str(exc))
    events = web.state.daemon.events
    fox = web.state.daemon.foxglove
    if log_format == "json":
        events.emit("serving", url=f"http://{host}:{port}/", ws="/ws", journal=str(state_dir),
                    mode="localization" if map_dir else "mapping", pid=os.getpid(),
                    **({"foxglove": f"ws://{foxglove_host}:{fox.port}/"} if fox is not None else {}))
    else:
        err.print(f"graphloc daemon on http://{host}:{port}/ (ws /ws), journal {state_dir}/, "
                  f"mode {'localization' if map_dir else 'mapping'}, pid {os.getpid()}")
        if fox is not None:
            err.print(f"Foxglove view on ws://{foxglove_host}:{fox.port}/" + (" (token required)" if token else ""))
    try:
        serve_app(web, log_level=log_level)
    except (LogReadError, ValueError) as exc:
        _fail(str(exc))


@app.command("replay")
def replay_cmd(
    log: Path = typer.Argument(..., help="any log graphloc reads (rosbag/MCAP, KITTI raw, CARMEN, NMEA)"),
    port: int = typer.Option(8765, "--port", "-p"),
    host: str = typer.Option("127.0.0.1", "--host"),
    rate: float = typer.Option(1.0, "--rate", "-r", help="x real time; 0 = as fast as acknowledged"),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="keyframe poses received (TUM)"),
    imu_out: Optional[Path] = typer.Option(None, "--imu-out", help="IMU-rate poses received (TUM)"),
    fmt: Optional[str] = typer.Option(None, "--format", help="reader name; default: detect"),
    max_messages: Optional[int] = typer.Option(None, "--max-messages", help="stop after this many"),
    token: Optional[str] = typer.Option(None, "--token", envvar="GRAPHLOC_TOKEN"),
    wait: float = typer.Option(60.0, "--wait", help="seconds to wait for the daemon to answer before giving up"),
) -> None:
    """Stream a log to a daemon in (scaled) real time and record the poses it answers with."""
    from rich.markup import escape

    from ..core.rejections import LogReadError
    from .replay import replay

    if not 1 <= port <= 65535:
        _fail(f"port {port} is not a TCP port (1..65535)")
    if not wait >= 0:
        _fail(f"--wait {wait}: seconds, at least 0")

    def say(text: str) -> None:
        err.print(escape(text), highlight=False, soft_wrap=True)

    try:
        res = replay(log, f"ws://{host}:{port}/ws", rate, out, token, fmt, max_messages, imu_out=imu_out, wait_s=wait,
                     say=say)
    except (LogReadError, ValueError, ConnectionError) as exc:
        _fail(str(exc))
    st = res.stats
    console.print(f"{res.messages} messages in {res.wall_s:.1f} s: {st.acked} acknowledged, "
                  f"{sum(st.rejected.values())} rejected, {st.resent} resent after {st.reconnects} reconnects")
    for reason, n in sorted(st.rejected.items()):
        console.print(f"  rejected: {reason} x{n}")
    kf = res.poses.count("keyframe")
    console.print(f"{len(res.poses)} poses back ({kf} keyframe)")
    for kind, q in sorted(res.round_trip_ms().items()):
        console.print(f"  round trip {kind}: p50 {q['p50']:.2f} ms, p99 {q['p99']:.2f} ms (n={q['n']})")
    if out is not None:
        console.print(f"poses: {out}")
    if not res.drained:
        _fail("the daemon did not acknowledge everything before the timeout", code=1)


if __name__ == "__main__":  # pragma: no cover
    app()
