"""`hrm certs`: throw-away certificates for Zenoh TLS (a CA and CA-signed leaves, `openssl` CLI).

Zenoh (rustls) refuses a bare self-signed certificate used as its own root; it accepts a
separate CA and leaves signed by it with a subjectAltName for every name or address the
other side dials.  This writes, into OUT_DIR:

    ca.pem, ca.key                the certificate authority (keep ca.key away from hosts)
    NAME.pem, NAME.key            one leaf per name: `router` (server, with the SANs of
                                  --host) and client leaves (`estimator`, `robot`, ... ,
                                  CN = the name, for mutual TLS and `cert_common_names`)

For tests and trials only: keys are unencrypted and the CA lives next to them.
"""

from __future__ import annotations

import argparse
import ipaddress
import shutil
import subprocess
import tempfile
from pathlib import Path

#: client leaves made by default (one per role in examples/zenoh)
DEFAULT_CLIENTS = ("estimator", "robot", "viewer", "operator")
DEFAULT_HOSTS = ("localhost", "127.0.0.1")


def openssl_available() -> bool:
    """True when the `openssl` command is on PATH (Debian package `openssl`)."""
    return shutil.which("openssl") is not None


def _run(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def _san(hosts: tuple[str, ...]) -> str:
    entries = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            entries.append(f"IP:{h}")
        except ValueError:
            entries.append(f"DNS:{h}")
    return "subjectAltName=" + ",".join(entries)


def _leaf(out: Path, name: str, hosts: tuple[str, ...], usage: str, days: int) -> None:
    key, csr, crt = out / f"{name}.key", out / f"{name}.csr", out / f"{name}.pem"
    _run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
         "-keyout", str(key), "-subj", f"/CN={name}", "-out", str(csr))
    with tempfile.NamedTemporaryFile("w", suffix=".ext", delete=False) as ext:
        ext.write(f"{_san(hosts)}\nbasicConstraints=CA:FALSE\n"
                  f"keyUsage=digitalSignature\nextendedKeyUsage={usage}\n")
    try:
        _run("x509", "-req", "-in", str(csr), "-CA", str(out / "ca.pem"),
             "-CAkey", str(out / "ca.key"), "-CAcreateserial", "-days", str(days),
             "-sha256", "-extfile", ext.name, "-out", str(crt))
    finally:
        Path(ext.name).unlink()
        csr.unlink()


def make_certs(
    out_dir: str | Path,
    hosts: tuple[str, ...] = DEFAULT_HOSTS,
    clients: tuple[str, ...] = DEFAULT_CLIENTS,
    days: int = 30,
) -> Path:
    """Write a CA, a `router` server leaf for `hosts` and one client leaf per name; returns out_dir."""
    if not openssl_available():
        raise FileNotFoundError("the openssl command is needed (Debian: apt-get install openssl)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
         "-keyout", str(out / "ca.key"), "-subj", "/CN=hrm throw-away CA", "-days", str(days),
         "-addext", "basicConstraints=critical,CA:TRUE",
         "-addext", "keyUsage=critical,keyCertSign,cRLSign", "-out", str(out / "ca.pem"))
    _leaf(out, "router", tuple(hosts), "serverAuth,clientAuth", days)
    for name in clients:
        _leaf(out, name, (name,), "clientAuth", days)
    (out / "ca.srl").unlink(missing_ok=True)
    return out


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "certs", help="make throw-away TLS certificates for Zenoh (CA + CA-signed leaves)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", nargs="?", default="certs", help="output directory (default: %(default)s)")
    p.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="subjectAltName of the router certificate, repeatable "
                        f"(default: {', '.join(DEFAULT_HOSTS)})")
    p.add_argument("--client", action="append", default=[], metavar="NAME",
                   help=f"client certificate CN, repeatable (default: {', '.join(DEFAULT_CLIENTS)})")
    p.add_argument("--days", type=int, default=30, help="validity (default: %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = make_certs(args.out_dir, tuple(args.host) or DEFAULT_HOSTS,
                     tuple(args.client) or DEFAULT_CLIENTS, args.days)
    print(f"hrm certs: wrote {', '.join(sorted(p.name for p in out.iterdir()))} to {out}")
    return 0
