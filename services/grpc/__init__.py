"""HiMo over gRPC (``himo.v1.Himo``): contract in ``proto/himo/v1/himo.proto``, docs in docs/grpc.md.

* :mod:`.server` — lifecycle: ``start_grpc_server`` (grpc.aio; embeddable in the REST app's loop),
  ``GrpcHandle`` and ``python -m services.grpc.server``; built from :mod:`.servicer` (the RPCs),
  :mod:`.session` (stream sessions: open, resume, credit), :mod:`.chunks` (reassembly of chunked
  frames, the server-wide buffer budget), :mod:`.limits`, :mod:`.cost` (unary deadline bound),
  :mod:`.errors` (statuses) and :mod:`.security` (API keys, TLS).
* :mod:`.client` — ``undistort`` (unary) and ``stream_scene`` (bidirectional stream with credit
  and automatic resume).
* :mod:`.stream_cli` — the ``himo stream`` click command.
* :mod:`.wire` — limits, client channel options, packing of frames and results.
* :mod:`._gen` — generated stubs (``python -m services.grpc.codegen`` regenerates them).

Nothing is imported here so that importing one part does not pull in the others.
"""
