"""``bslam view RUN_DIR [--web]``: open a run's Rerun recording (native viewer, or web viewer on 127.0.0.1)."""

from __future__ import annotations

import signal
import time

from bslam.cli._args import port


def register(sub) -> None:
    p = sub.add_parser("view", help="open a run's recording (run.rrd) in the Rerun viewer",
                       description="Open RUN_DIR/run.rrd in the native Rerun viewer, or with --web serve it to "
                                   "Rerun's web viewer bound to 127.0.0.1 only and print the URL.")
    p.add_argument("run_dir", help="run folder (or an .rrd file)")
    p.add_argument("--web", action="store_true", help="serve to the web viewer instead of opening a window")
    p.add_argument("--port", type=port, default=0, help="web viewer HTTP port (default: a free port)")
    p.add_argument("--grpc-port", type=port, default=0, help="gRPC port the viewer reads from (default: a free port)")
    p.add_argument("--bind", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; anything else exposes the run to the network)")
    p.set_defaults(func=_view)


def _view(args) -> int:
    from bslam.viz.viewer import serve_web, view

    if not args.web:
        print(view(args.run_dir))
        return 0

    def _terminate(signum, frame):  # SIGTERM/SIGHUP: stop the viewer server too (it runs in its own session)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGHUP, _terminate)
    srv = serve_web(args.run_dir, host=args.bind, web_port=args.port or None, grpc_port=args.grpc_port or None)
    try:  # everything after the server started is inside the try, so any interrupt stops it
        print(f"serving {srv.rrd} on {args.bind} (web viewer port {srv.web_port}, gRPC port {srv.grpc_port})")
        print(f"open: {srv.url}", flush=True)
        print("press Ctrl-C to stop", flush=True)
        while srv.process.poll() is None:
            time.sleep(0.5)
        print(f"rerun exited with code {srv.process.returncode}")
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        srv.stop()
