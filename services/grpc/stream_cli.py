"""``himo stream``: replay a scene over the gRPC stream as a vehicle would, write the results.

This module only defines the click command :data:`stream`; ``services/cli.py`` registers it
(``main.add_command(stream)``). Usable on its own too: ``python -m services.grpc.stream_cli``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Optional

import click
import numpy as np

__all__ = ["stream"]


def _pct(values: list[float], q: float) -> float:
    v = [x for x in values if np.isfinite(x)]
    return float(np.percentile(v, q)) if v else float("nan")


@click.command("stream")
@click.argument("scene_path", metavar="SCENE", type=click.Path(exists=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Result file to write (a copy of the scene with lidar_undistorted, comp_dis, flow_est).")
@click.option("--target", required=True, metavar="HOST:PORT", help="The HiMo gRPC server.")
@click.option("--mode", type=click.Choice(["centred", "causal"]), default="centred", show_default=True,
              help="centred: frame t answered once t+1 arrived (window t-1,t,t+1; one frame of latency). "
                   "causal: answered at once with t-1,t only.")
@click.option("--realtime/--no-realtime", default=False, show_default=True,
              help="Send frames at the sensor rate (by their timestamps) instead of as fast as credit allows.")
@click.option("--estimator", default="", help="Estimator name (default: the server's default).")
@click.option("--option", "-O", "options", multiple=True, metavar="KEY=VALUE",
              help="An estimator option (repeatable), checked by the server like `himo undistort -O`.")
@click.option("--session-id", default=None, help="Session id (default: a new UUID).")
@click.option("--chunk-kib", type=click.IntRange(1, 65536), default=1024, show_default=True,
              help="Chunk size of serialized frames.")
@click.option("--sensor-hz", type=float, default=None,
              help="LiDAR rotation rate when the file does not say (T = 1/rate).")
@click.option("--connect-timeout", type=click.FloatRange(0.1, 600), default=10.0, show_default=True,
              help="Seconds to wait for the server on each (re)connect.")
@click.option("--reconnects", type=click.IntRange(0, 100), default=5, show_default=True,
              help="Reconnect-and-resume attempts after UNAVAILABLE.")
@click.option("--api-key", default=None, envvar="HIMO_API_KEY", show_envvar=True,
              help="API key, sent as 'x-api-key' metadata (servers with HIMO_API_KEYS require one). "
                   "Prefer the environment variable: a flag is visible in the process list.")
@click.option("--tls/--no-tls", "use_tls", default=False, show_default=True,
              help="Connect with TLS (implied by --tls-ca/--tls-cert); without --tls-ca the "
                   "system's root certificates verify the server.")
@click.option("--tls-ca", type=click.Path(dir_okay=False, exists=True), default=None,
              help="PEM CA bundle that signed the server certificate.")
@click.option("--tls-cert", type=click.Path(dir_okay=False, exists=True), default=None,
              help="PEM client certificate, for servers that require mutual TLS (with --tls-key).")
@click.option("--tls-key", type=click.Path(dir_okay=False, exists=True), default=None,
              help="PEM private key of --tls-cert.")
@click.option("--tls-server-name", default=None,
              help="Check the server certificate against this name instead of the target host.")
def stream(scene_path: Path, output: Path, target: str, mode: str, realtime: bool, estimator: str,
           options: tuple[str, ...], session_id: Optional[str], chunk_kib: int, sensor_hz: Optional[float],
           connect_timeout: float, reconnects: int, api_key: Optional[str], use_tls: bool,
           tls_ca: Optional[str], tls_cert: Optional[str], tls_key: Optional[str],
           tls_server_name: Optional[str]) -> None:
    """Stream SCENE to a HiMo gRPC server and write the undistorted result to -o."""
    import grpc

    from himo_lib.errors import HimoError
    from himo_lib.io import load_scene
    from himo_lib.io.h5 import write_result
    from himo_lib.types import SceneResult

    from .client import ProtocolError, stream_scene, tls_credentials

    try:
        if sensor_hz is not None and not sensor_hz > 0:
            raise click.BadParameter("must be > 0", param_hint="--sensor-hz")
        if (tls_cert is None) != (tls_key is None):
            raise click.BadParameter("a client certificate needs both --tls-cert and --tls-key",
                                     param_hint="--tls-cert/--tls-key")
        credentials = None
        if use_tls or tls_ca or tls_cert:
            credentials = tls_credentials(tls_ca, tls_cert, tls_key)
        scene = load_scene(scene_path, sensor_period_s=None if sensor_hz is None else 1.0 / sensor_hz)
        t0 = time.perf_counter()
        items = []
        opts = {}
        for text in options:  # typed and checked by the server; here only split
            key, eq, value = text.partition("=")
            if not eq or not key.strip():
                raise click.BadParameter(f"{text!r}: expected KEY=VALUE", param_hint="--option")
            opts[key.strip()] = value.strip()
        for it in stream_scene(scene, target, mode=mode, realtime=realtime, session_id=session_id,
                               estimator=estimator, options=opts, chunk_bytes=chunk_kib * 1024,
                               connect_timeout_s=connect_timeout, max_reconnects=reconnects,
                               api_key=api_key or None, credentials=credentials,
                               tls_server_name=tls_server_name):
            items.append(it)
        wall = time.perf_counter() - t0
        named = next((i.estimator for i in items if i.estimator), "")  # the server's own name for it
        result = SceneResult(scene_id=scene.scene_id, estimator=named or estimator or "server-default",
                             sensor_period_s=scene.sensor_period_s,
                             frames=tuple(i.result for i in items),
                             timings_s={"per_frame": [i.compute_s for i in items],
                                        "total": sum(i.compute_s for i in items)})
        source = scene_path if scene_path.suffix.lower() == ".h5" else None
        write_result(result, output, scene=scene, source=source)
    except click.BadParameter:
        raise
    except grpc.RpcError as exc:
        click.echo(f"error: gRPC {exc.code().name}: {exc.details()}", err=True)
        sys.exit(2)
    except (HimoError, ProtocolError, OSError, ValueError) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    lat = [i.latency_s for i in items]
    comp = [i.compute_s for i in items]
    added = [a - c for a, c in zip(lat, comp)]
    reconnects = max((i.attempt for i in items), default=0)
    click.echo(f"streamed {len(items)} frames ({mode}{', realtime' if realtime else ''}) in {wall:.2f} s "
               f"= {len(items) / wall if wall > 0 else float('nan'):.2f} frames/s; reconnects {reconnects}")
    click.echo(f"latency send->result  p50 {_pct(lat, 50) * 1e3:.0f} ms  p90 {_pct(lat, 90) * 1e3:.0f} ms  "
               f"p99 {_pct(lat, 99) * 1e3:.0f} ms  max {max(lat, default=float('nan')) * 1e3:.0f} ms")
    click.echo(f"server compute        p50 {_pct(comp, 50) * 1e3:.0f} ms; added latency p50 "
               f"{_pct(added, 50) * 1e3:.0f} ms")
    if realtime:
        cap = [i.capture_latency_s for i in items]
        click.echo(f"latency capture->result p50 {_pct(cap, 50) * 1e3:.0f} ms  p99 {_pct(cap, 99) * 1e3:.0f} ms")
    click.echo(f"wrote {output}")


if __name__ == "__main__":  # pragma: no cover
    stream()
