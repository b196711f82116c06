"""`viscera serve [MODEL_FILE]`: the browser viewer for a saved reduced model.

Loads the reduced model (.vrom; without MODEL_FILE the default real-time liver, as `viscera demo`
picks it: the shipped patched model of --level when there is one, else the shipped hyper-reduced
global model (--global-model always), or --paper-model for the paper way's),
starts the real-time loop on it at --rate-hz and serves the viewer at http://HOST:PORT (127.0.0.1
unless --host says otherwise). --udp HOST:PORT also serves the loop to a haptic device over UDP
and prints the address it listens on. Host names that
resolve are accepted (e.g. localhost); an address other than loopback must be asked for
explicitly and is reported as reachable from the network (there is no authentication).
Ctrl-C stops cleanly.
"""

from __future__ import annotations

import argparse
import ipaddress
import socket
import sys
from pathlib import Path


def add_server_options(p: argparse.ArgumentParser) -> None:
    """The options `demo` and `serve` share."""
    p.add_argument("--host", default="127.0.0.1",
                   help="address or host name to bind (default 127.0.0.1: this machine only; 0.0.0.0 for "
                        "every interface, reachable from the network without authentication)")
    p.add_argument("--port", type=int, default=8080, help="TCP port of the viewer (default 8080; the next free "
                   "one is used if it is taken)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="physics loop rate [Hz] (default 1000)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser, only print the URL")
    p.add_argument("--no-error-check", action="store_true",
                   help="[flag] show the model's coverage indicator instead of running the Newton-step error check "
                        "beside the loop of a hyper-reduced model (default: the check runs at most 10 times per "
                        "second [Hz] on a thread of its own)")
    p.add_argument("--report-every-s", type=float, default=5.0,
                   help="print the loop's achieved rate every this many seconds [s] (default 5)")


def check_server_options(args: argparse.Namespace) -> None:
    """Raises CliError on values the loop or the server would refuse later, less clearly."""
    from viscera.cli import CliError

    if not 0 < args.port < 65536:
        raise CliError(f"--port {args.port} is not a TCP port", hint="use 1024..65535, e.g. --port 8080")
    if not args.rate_hz > 0:
        raise CliError(f"--rate-hz {args.rate_hz} must be positive", hint="haptics wants 500-1000, e.g. --rate-hz 1000")
    if not args.report_every_s > 0:
        raise CliError(f"--report-every-s {args.report_every_s} must be positive")
    args.host = resolve_host(args.host, "--host")


def resolve_host(host: str, option: str) -> str:
    """The IP address (literal) to bind for ``host`` (an IP literal or a host name that resolves),
    or CliError at once; says on stderr when the address is not loopback (reachable from the
    network), which the user asked for explicitly by giving it."""
    from viscera.cli import CliError

    name = host.strip("[]")
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        try:
            infos = socket.getaddrinfo(name, None, socket.AF_INET, socket.SOCK_STREAM)
        except (socket.gaierror, UnicodeError, ValueError) as e:
            raise CliError(f"{option} {host!r} is neither an IP address nor a host name that resolves ({e})",
                           hint=f"use an address of this machine, e.g. {option} 127.0.0.1") from None
        if not infos:
            raise CliError(f"{option} {host!r} resolves to no IPv4 address", hint=f"e.g. {option} 127.0.0.1")
        ip = ipaddress.ip_address(infos[0][4][0])
    family = socket.AF_INET6 if ip.version == 6 else socket.AF_INET
    try:  # an address of another machine would make the server retry ports for minutes
        with socket.socket(family, socket.SOCK_DGRAM) as probe:
            probe.bind((str(ip), 0))
    except OSError as e:
        raise CliError(f"{option} {host}: cannot listen on {ip}, it is not an address of this machine ({e.strerror})",
                       hint="use 127.0.0.1 (this machine only) or an address of one of its interfaces") from None
    if not ip.is_loopback:
        where = "every interface" if ip.is_unspecified else f"{ip}"
        print(f"warning: {option} {host}: listening on {where}, reachable from other machines (no "
              "authentication); leave it out to stay on 127.0.0.1", file=sys.stderr, flush=True)
    return str(ip)


def parse_udp(text: str | None) -> str | None:
    """Checks a ``HOST:PORT`` UDP address and returns it as ``IP:PORT`` (a host name is resolved:
    the loop binds IP literals), or raises CliError."""
    from viscera.cli import CliError

    if text is None:
        return None
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise CliError(f"--udp {text!r} is not HOST:PORT", hint="e.g. --udp 127.0.0.1:9870 or --udp localhost:9870")
    ip = resolve_host(host, "--udp")
    return f"[{ip}]:{port}" if ":" in ip else f"{ip}:{port}"


def plain_help(doc: str | None) -> str:
    """A module docstring as ``--help`` text: without reST's double backticks."""
    return (doc or "").replace("``", "")


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `serve` subcommand."""
    p = sub.add_parser("serve", help="serve a saved reduced model in the browser viewer",
                       description=plain_help(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model_file", metavar="MODEL_FILE", type=Path, nargs="?", default=None,
                   help="a saved reduced model (.vrom); default: the default real-time liver (see --paper-model)")
    add_server_options(p)
    from viscera.cli.demo import add_model_options

    add_model_options(p)
    p.add_argument("--udp", metavar="HOST:PORT", default=None,
                   help="also serve the loop to a haptic device over UDP at this address (IP or host name; "
                        "the address actually bound is printed)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera serve`."""
    from viscera.cli import CliError
    from viscera.viewer import ViewerApp, reduced_model_catalog, require_realtime, run_viewer
    from viscera.viewer.sources import material_name

    check_server_options(args)
    udp = parse_udp(args.udp)
    path: Path | None = args.model_file
    if path is not None and not path.is_file():
        raise CliError(f"no reduced model at {path}", hint="leave MODEL_FILE out for the default real-time liver (as "
                       "`viscera demo` picks it), or pass a file `viscera demo --rebuild` built into "
                       "results/cache/liver-hyper-l0-<hash>.vrom")
    try:
        require_realtime()
    except RuntimeError as e:
        raise CliError(str(e)) from None
    from viscera.rom.reduced_model import ReducedModelFileError, read_header

    if path is None:
        from viscera.cli.demo import default_model

        path = default_model(args)
    else:  # a version 5 patched file: its columns recomputed once with progress (then cached)
        from viscera.rom.reduced_model import prime_columns_cache

        try:
            prime_columns_cache(path, args.cache_dir)
        except ReducedModelFileError as e:
            raise CliError(str(e)) from None

    try:  # the header names the material; the catalog's load is the one that forms the bases
        material = read_header(path).get("material") or {}
    except ReducedModelFileError as e:
        raise CliError(str(e)) from None
    preset = material_name(material, fallback=path.stem)
    catalog = reduced_model_catalog({preset: path}, rate_hz=args.rate_hz, udp_bind=udp,
                                    error_check=not args.no_error_check,
                                    missing=_other_presets(preset), cache_dir=args.cache_dir)
    app = ViewerApp(catalog, host=args.host, port=args.port)
    return run_viewer(app, open_browser=not args.no_browser, report_every_s=args.report_every_s)


def _other_presets(have: str) -> dict[str, str]:
    """The built-in presets other than ``have``, each with why it is not offered."""
    from viscera.materials import PRESETS

    return {name: "no reduced model for it here (serve a model trained with it)" for name in PRESETS if name != have}
