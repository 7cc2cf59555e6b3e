"""``handle client DEVICE ...``: run one device's acquisition client.

Device options come from ``[device]`` in ``client.toml`` and from the command
line (``--port``, ``--can-interface``/``--can-channel``, ``--rate``,
``--option KEY=VALUE``); command-line options win. Example client.toml::

    [client]
    id = "glove"
    device = "cyberglove"
    data = "/srv/handle/data"
    ntp_server = "lab-server"
    [device]
    port = "/dev/rfcomm0"
    rate_hz = 100
    [zenoh]
    connect = ["tls/lab-server:7447"]
    [zenoh.tls]
    root_ca = "certs/ca.pem"
    [zenoh.auth]
    user = "glove"
    password = "..."
"""

from __future__ import annotations

import argparse
import os


def register(subparsers) -> None:
    from acq_common.transports import TRANSPORTS
    from acq_common.zenoh_config import add_zenoh_args

    from .devices import DRIVERS

    p = subparsers.add_parser(
        "client", help="run an acquisition client for one device",
        description="Connect to the coordinator, record the device to XML and MCAP on every run, "
                    "report status and live data, serve the files for collection. The coordinator is found at "
                    "--connect, else $HANDLE_CONNECT, else the [zenoh] connect of the config, else "
                    "tcp/127.0.0.1:7447; the client retries until it answers.",
    )
    p.add_argument("device", nargs="?", help=f"device name ({', '.join(DRIVERS)})")
    p.add_argument("--id", dest="client_id", help="client id (default: the device name)")
    p.add_argument("--data", help="folder for the recordings (default ./data)")
    p.add_argument("--config", help="client.toml with [client], [device] and [zenoh] tables (default: $HANDLE_CONFIG)")
    for transport in TRANSPORTS.values():
        for option, flag, text in transport.flags:
            p.add_argument(flag, dest=_flag_dest(flag), metavar=option.upper(), help=text)
    p.add_argument("--rate", type=float, help="sampling rate in Hz (device default if omitted)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="extra driver option (VALUE parsed as JSON when it can be)")
    p.add_argument("--accept-other-device", action="store_true",
                   help="after a reconnect, record whatever unit answers on the port even if it says it is another "
                        "one (another serial number, firmware or station map); by default it is refused and the "
                        "time it is away is recorded as an outage")
    p.add_argument("--lsl-outlet", action="store_true",
                   help="also publish every stream of the device as a Lab Streaming Layer outlet, so LabRecorder and "
                        "other LSL tools see it (needs pylsl; docs/lsl.md)")
    p.add_argument("--ntp-server", help="NTP server whose view of this clock is recorded (HOST or HOST:PORT)")
    p.add_argument("--status-period", type=float, help="seconds between status publications (default 1)")
    p.add_argument("--live-hz", type=float, help="decimated live data rate per stream (default 30, 0 = off)")
    p.add_argument("--probe-period", type=float, help="seconds between clock-offset probes (default 5)")
    p.add_argument("--simulate-clock-offset-ms", type=float, default=0.0,
                   help="testing aid: run this client on a clock shifted by this much")
    p.add_argument("--exit-with-stdin", action="store_true",
                   help="stop (closing the recording cleanly) when standard input closes: for a client "
                        "started by another program, which may end without stopping it (the local lab does this)")
    add_zenoh_args(p)
    p.set_defaults(func=run_client, parser=p)


def run_client(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading

    from acq_common.cli import setup_logging, stop_at_end_of_input
    from acq_common.errors import ConfigError
    from acq_common.transports import missing_link
    from acq_common.zenoh_config import load_config, settings_from

    from .client import AcqClient
    from .client_options import ClientOptions
    from .clocksync import skewed_clock
    from .devices import driver_class, driver_transport
    from .malloc_arenas import limit_malloc_arenas

    limit_malloc_arenas()  # before any of the client's threads
    setup_logging(logging.INFO)
    conf, base = load_config(args)
    table = conf.get("client", {})
    device = args.device or table.get("device")
    if not device:
        args.parser.error("give the device name (handle client DEVICE) or [client] device in the config")
    cid = args.client_id or table.get("id") or device
    data = args.data or table.get("data") or "data"
    if not os.path.isabs(data) and base != "." and not args.data:
        data = os.path.join(base, data)
    clock = skewed_clock(int(args.simulate_clock_offset_ms * 1e6)) if args.simulate_clock_offset_ms else None
    dev_conf = {**conf.get("device", {}), **_device_args(args)}
    if clock is not None:
        dev_conf["clock"] = clock
    lacking = missing_link(driver_transport(device), device, dev_conf)
    if lacking:
        args.parser.error(lacking)
    ntp_host, ntp_port = _host_port(args.ntp_server or table.get("ntp_server"))
    opts = ClientOptions(client_id=cid, data_dir=data, zenoh=settings_from(args, conf, base),
                         ntp_server=ntp_host, ntp_port=ntp_port)
    for opt, attr in (("status_period", "status_period_s"), ("live_hz", "live_hz"), ("probe_period", "probe_period_s")):
        value = getattr(args, opt) if getattr(args, opt) is not None else table.get(opt)
        if value is not None:
            setattr(opts, attr, float(value))
    if clock is not None:
        opts.clock = clock
    try:
        dev = driver_class(device)(**dev_conf)
    except TypeError as exc:
        raise ConfigError(f"{device}: bad driver option: {exc}") from exc
    if args.lsl_outlet:
        from .lsl_outlet import attach

        attach(dev, cid, dev.clock)
    # A file-size limit must fail the write (EFBIG, reported as disk full), not kill the recorder.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.exit_with_stdin:
        threading.Thread(target=stop_at_end_of_input, args=(stop,), name="stdin-watch", daemon=True).start()
    logging.getLogger("handle.client").info("client %s (%s) starting, data in %s", cid, device, data)
    client = AcqClient(dev, opts)
    client.serve(stop)
    if not client.released:  # its session's close still waits for a silent link: no longer
        from .shutdown import exit_now

        exit_now(0)
    return 0


def _device_args(args: argparse.Namespace) -> dict:
    from acq_common.transports import TRANSPORTS

    out: dict = {}
    for transport in TRANSPORTS.values():
        for option, flag, _ in transport.flags:
            value = getattr(args, _flag_dest(flag))
            if value:
                out[option] = value
    if args.rate:
        out["rate_hz"] = args.rate
    if args.accept_other_device:
        out["accept_other_device"] = True
    from .devices.options import parse_options

    out.update(parse_options(args.option))
    return out


def _flag_dest(flag: str) -> str:
    """argparse's name for a link flag; the camera's ``--device`` would be the positional's."""
    dest = flag.lstrip("-").replace("-", "_")
    return "link_device" if dest == "device" else dest


def _host_port(value: str | None) -> tuple[str | None, int]:
    if not value:
        return None, 123
    host, sep, port = value.rpartition(":")
    if sep and port.isdigit():
        return host, int(port)
    return value, 123
