"""The ``himo`` command: the library's commands (:mod:`himo_lib.cli`) plus the service's
``serve``, ``worker``, ``submit`` and ``stream``. himo_lib itself never imports the service.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Optional

import click

from himo_lib.cli import _friendly, main
from himo_lib.cli import demo as _library_demo
from himo_lib.cli import demo_report
from himo_lib.estimators import DEFAULT_ESTIMATOR

from services.config import WORKER_QUEUES

__all__ = ["main"]


def _settings_or_exit(command: str, check_model: bool = False, **overrides):
    """The validated settings, or one line naming the bad variable and exit status 2; with
    ``check_model`` the served model file must load too (``HIMO_MODEL``; services.models)."""
    from himo_lib.errors import ConfigError
    from services.config import Settings

    try:
        settings = Settings.from_env(**overrides)
        if check_model:
            from services.models import check_served

            check_served(settings)
        if command in ("serve", "worker"):
            from services.malloc import tune

            tune(settings.malloc_tune)  # before the sandbox and the pool start: they inherit it
            if command == "serve" and settings.malloc_tune:
                from services.malloc import pretouch

                pretouch(settings.malloc_pretouch_mb)  # the worker's pool children do it after their fork
        return settings
    except ConfigError as exc:
        click.echo(f"himo {command}: configuration error: {exc}", err=True)
        sys.exit(2)


def _env_epilog() -> str:
    from services.config import env_help

    # \b: click prints the table as it is (no re-wrapping)
    return "Environment variables (every one optional):\n\n\b\n" + env_help()


@main.command(epilog=_env_epilog())
@click.option("--host", default="127.0.0.1", show_default=True, help="Interface to bind (0.0.0.0 in containers).")
@click.option("--port", default=8000, show_default=True, type=int, help="HTTP port.")
@click.option("--grpc-port", default=50051, show_default=True, type=int,
              help="gRPC port (Undistort, StreamUndistort, health, reflection); -1 disables gRPC.")
@click.option("--redis-url", default=None, envvar="HIMO_REDIS_URL",
              help="Redis for the job store and the Celery broker [env HIMO_REDIS_URL]. "
                   "Unset: embedded mode, jobs run in this process.")
@click.option("--estimator", default=None, envvar="HIMO_ESTIMATOR", help="Default estimator [env HIMO_ESTIMATOR].")
@click.option("--log-level", default="info", show_default=True)
@click.option("--grace", default=30.0, show_default=True, type=float,
              help="SIGTERM: seconds to finish in-flight requests; the process exits by then even if a job is stuck.")
@click.option("--no-rest", is_flag=True, default=False,
              help="gRPC only (no REST API): stream servers scaled apart from the REST API.")
@click.option("--ops-port", default=-1, show_default=True, type=int,
              help="With --no-rest: plain-HTTP /healthz, /readyz, /metrics (probes, Prometheus, autoscaling "
                   "on himo_grpc_active_streams); -1 = none.")
def serve(host: str, port: int, grpc_port: int, redis_url: Optional[str], estimator: Optional[str],
          log_level: str, grace: float, no_rest: bool, ops_port: int) -> None:
    """Run the REST API (and the gRPC server) — embedded without --redis-url."""
    import logging
    import threading

    # force: the group's own basicConfig (himo -v) already ran at WARNING, which would silence --log-level
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        force=True)
    settings = _settings_or_exit("serve", check_model=True, redis_url=redis_url, estimator=estimator)
    if no_rest:
        if grpc_port < 0:
            click.echo("himo serve: --no-rest with --grpc-port -1 would serve nothing; fix: give a gRPC port",
                       err=True)
            sys.exit(2)
        from services.grpc.server import main as grpc_main

        click.echo(f"himo serve: gRPC only on {host}:{grpc_port} (no REST)", err=True)
        sys.exit(grpc_main(["--port", str(grpc_port), "--host", host, "--estimator", settings.estimator,
                            "--grace", str(grace), "--ops-port", str(ops_port)]
                           + (["--redis-url", redis_url] if redis_url else [])
                           + (["-v"] if log_level.lower() in ("info", "debug") else [])))

    import uvicorn

    from services.api.app import create_app
    from services.api.protocol import MAX_HEADER_BYTES, guarded_protocol
    mode = f"Celery workers on {_redact(redis_url)}" if redis_url else "embedded (in-process jobs; no Redis)"
    click.echo(f"himo serve: http://{host}:{port} (docs /docs), gRPC :{grpc_port}, {mode}", err=True)
    app = create_app(settings, grpc_port=None if grpc_port < 0 else grpc_port, grpc_host=host)
    config = uvicorn.Config(app, host=host, port=port, log_level=log_level, loop="asyncio", access_log=False,
                            http=guarded_protocol(settings.header_timeout_s),
                            h11_max_incomplete_event_size=MAX_HEADER_BYTES,
                            timeout_graceful_shutdown=max(1, int(grace)), limit_concurrency=2048)
    import time

    def _deadline() -> None:  # a job thread stuck in native code must not keep the process alive
        time.sleep(grace + 10.0)
        logging.getLogger("himo.serve").error("still running %.0f s after SIGTERM: exiting now", grace + 10.0)
        os._exit(1)

    class _Server(uvicorn.Server):
        deadline_armed = False

        def handle_exit(self, sig, frame) -> None:
            if not self.deadline_armed:
                self.deadline_armed = True
                threading.Thread(target=_deadline, daemon=True, name="himo-exit-deadline").start()
            super().handle_exit(sig, frame)

    server = _Server(config)
    server.run()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    # in-flight requests are answered and the lifespan has shut down; job threads of embedded
    # mode that are still computing hold nothing that survives the process (embedded jobs are
    # in memory only), so do not wait for them
    os._exit(0 if server.started else 1)


def _redact(url: Optional[str]) -> str:
    """A Redis URL without its password (for logs)."""
    if not url or "@" not in url:
        return url or ""
    scheme, _, rest = url.partition("://")
    return f"{scheme}://***@{rest.rsplit('@', 1)[1]}"


@main.command(epilog=_env_epilog())
@click.option("--redis-url", required=True, envvar="HIMO_REDIS_URL", help="Redis broker [env HIMO_REDIS_URL].")
@click.option("--queues", default=",".join(WORKER_QUEUES), show_default=True,
              help="Queues to consume: himo.cpu (ground, compensation, metrics), himo.flow (scene flow), "
                   "himo.autolabel (auto-labelling, minutes per scene).")
@click.option("--concurrency", "-c", default=1, show_default=True, type=int, help="Pool processes.")
@click.option("--estimator", default=None, envvar="HIMO_ESTIMATOR", help="Estimator loaded at start.")
@click.option("--name", default=None, help="Worker node name (default himo-<queues>@<host>-<pid>).")
@click.option("--log-level", default="info", show_default=True)
def worker(redis_url: str, queues: str, concurrency: int, estimator: Optional[str], name: Optional[str],
           log_level: str) -> None:
    """Run a Celery worker (prefork pool; the estimator is loaded in each child), supervised:
    restarted with backoff if it exits on its own (e.g. Redis out of memory)."""
    # before any child starts: a bad setting or a model file that does not load is one line, status 2
    _settings_or_exit("worker", check_model=True, redis_url=redis_url, estimator=estimator)
    from services.worker.celery_app import run_worker

    sys.exit(run_worker(redis_url, queues=queues, concurrency=concurrency, node=name, log_level=log_level,
                        estimator=estimator))


@main.command()
@click.argument("scene_path", type=click.Path(exists=True, path_type=Path))
@click.option("--url", required=True, envvar="HIMO_URL", help="API base URL, e.g. http://localhost:8000.")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="Write the result HDF5 here (default: SCENE.result.h5).")
@click.option("--estimator", default=None)
@click.option("--sensor-hz", type=float, default=None)
@click.option("--wait", type=float, default=600.0, show_default=True, help="Seconds the server may hold the request.")
@click.option("--api-key", default=None, envvar="HIMO_API_KEY")
@_friendly
def submit(scene_path: Path, url: str, output: Optional[Path], estimator: Optional[str],
           sensor_hz: Optional[float], wait: float, api_key: Optional[str]) -> None:
    """Send a scene to a HiMo server and write the result (the CLI's result HDF5)."""
    import time

    from himo_lib.io import wire
    from services.client import HimoAPIError, HimoClient

    t0 = time.perf_counter()
    if scene_path.is_file() and scene_path.suffix.lower() in (".h5", ".hdf5"):
        body, enc = scene_path.read_bytes(), wire.HDF5
    else:
        from himo_lib.io import load_scene

        body, enc = wire.encode_scene(load_scene(scene_path), wire.ARRAYS), wire.ARRAYS
    out = output or scene_path.with_name(scene_path.stem + ".result.h5")
    try:
        with HimoClient(url, api_key=api_key) as c:
            data, headers = c.undistort(body, encoding=enc, accept=wire.HDF5, estimator=estimator,
                                        sensor_hz=sensor_hz, wait=wait)
    except HimoAPIError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except Exception as exc:  # connection refused, timeouts
        click.echo(f"error: {url}: {type(exc).__name__}: {exc}", err=True)
        sys.exit(2)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, out)
    msg = f"wrote {out} ({len(data) / 1e6:.1f} MB) in {time.perf_counter() - t0:.2f} s, job {headers.get('x-himo-job-id')}"
    if "x-himo-cde-total" in headers:
        msg += f"; CDE {float(headers['x-himo-cde-total']):.3f} m, MPE {float(headers['x-himo-mpe-total']):.3f} m"
    click.echo(msg)


@click.command(name="demo")
@click.option("-o", "--output", type=click.Path(file_okay=False, path_type=Path), default=Path("out/demo"),
              show_default=True, help="Folder for the scene, the result, the JSON report and the plots.")
@click.option("--rig", type=click.Choice(["av2", "truck"]), default="truck", show_default=True)
@click.option("--frames", type=click.IntRange(2, 100), default=5, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--estimator", "-e", default=DEFAULT_ESTIMATOR, show_default=True)
@click.option("--in-process", is_flag=True, help="Call the library directly instead of the embedded service.")
@click.pass_context
@_friendly
def demo(ctx, output: Path, rig: str, frames: int, seed: int, estimator: str, in_process: bool) -> None:
    """The main job on the embedded default: simulate a highway sequence, send it to an embedded
    HiMo service (the REST API with in-process jobs, no Redis) over HTTP, and print the CDE/MPE table
    before and after, with plots. Needs nothing running."""
    if in_process:
        return ctx.invoke(_library_demo, output=output, rig=rig, frames=frames, seed=seed, estimator=estimator)
    import socket
    import threading
    import time

    import uvicorn

    from himo_lib.io import wire
    from himo_lib.io.h5 import write_scene
    from himo_lib.sim import simulate
    from himo_lib.types import FrameResult, SceneResult
    from services.api.app import create_app
    from services.client import HimoClient
    from services.config import Settings

    output.mkdir(parents=True, exist_ok=True)
    click.echo(f"simulating {frames} sweeps of the {rig} rig (seed {seed}) ...")
    scene = simulate(rig=rig, frames=frames, seed=seed, progress=True)
    write_scene(scene, output / "scene.h5")
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    import dataclasses

    settings = dataclasses.replace(Settings.from_env(estimator=estimator), redis_url=None)  # embedded
    server = uvicorn.Server(uvicorn.Config(create_app(settings, grpc_port=None), host="127.0.0.1", port=port,
                                           log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    while not server.started:
        if not th.is_alive():
            raise click.ClickException("the embedded server did not start")
        time.sleep(0.05)
    url = f"http://127.0.0.1:{port}"
    click.echo(f"embedded HiMo service at {url} (docs {url}/docs); POST /v1/undistort ...")
    try:
        t0 = time.perf_counter()
        with HimoClient(url) as c:
            data, headers = c.undistort((output / "scene.h5").read_bytes(), encoding=wire.HDF5,
                                        accept=wire.HDF5, estimator=estimator)
            rt = time.perf_counter() - t0
            job = c.job(headers["x-himo-job-id"])
    finally:
        server.should_exit = True
        th.join(10)
    (output / "result.h5").write_bytes(data)
    arrays, meta = wire.decode_result(data, wire.HDF5)
    result = SceneResult(scene_id=scene.scene_id, estimator=estimator, sensor_period_s=scene.sensor_period_s,
                         frames=tuple(FrameResult(key=f.key, points_undistorted=arrays[f.key]["lidar_undistorted"],
                                                  comp_dis=arrays[f.key]["comp_dis"], flow_est=arrays[f.key]["flow_est"],
                                                  dynamic=arrays[f.key].get("dynamic_est"))
                                      for f in scene.frames))
    paths = demo_report(scene, result, output, label=f"HiMo ({estimator}, via the service)", extra={"job": job})
    n = sum(f.num_points for f in scene.frames) // len(scene)
    st = job["items"][0]["timings_s"]
    click.echo(f"\nservice round trip {rt:.2f} s for {len(scene)} frames of ~{n} points "
               f"(stages: " + ", ".join(f"{k} {v:.2f} s" for k, v in st.items()) + ")")
    click.echo(f"wrote {output}/scene.h5, result.h5, report.json and {len(paths)} plots in {output}/plots")


main.add_command(demo, name="demo")


def _register_stream() -> None:
    try:
        from services.grpc.stream_cli import stream
    except ImportError as exc:  # grpc extras not installed
        why = str(exc)  # `exc` itself is unbound once the except block ends

        @main.command(name="stream")
        def stream_missing() -> None:
            """Replay a scene over gRPC (needs the 'service' extra)."""
            click.echo(f"error: gRPC client unavailable ({why}); pip install 'himo[service]'", err=True)
            sys.exit(2)
        return
    main.add_command(stream, name="stream")


_register_stream()
