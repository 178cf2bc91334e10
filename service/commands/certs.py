"""graphmpc certs DIR: a small PKI for `--secure DIR` (mutual TLS + role ACL), made with openssl.

Writes ca.pem/ca.key, service.pem/.key (server and client auth, SAN localhost, 127.0.0.1 and each
--host) and one certificate per role (viewer, planner, operator) whose common name is the role:
Zenoh's access control matches it (`cert_common_names`). The crypto is openssl's and rustls'
(inside zenoh); nothing here does more than call the `openssl` CLI with fixed arguments.
docs/security.md says how to use your own PKI instead.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

HELP = "make a CA, a service certificate and viewer/planner/operator certificates for --secure"

# The roles a certificate may carry; schemas/session.py builds the ACL from the same names.
ROLE_CERTS = ("viewer", "planner", "operator")
SERVICE_CN = "service"  # the service's and router's own certificate (full access: infrastructure)


class CertError(RuntimeError):
    """openssl is missing or refused (its stderr is in the message)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="directory to write the certificates to (created if missing)")
    p.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME",
        help="another DNS name or IP address the service certificate is valid for, repeatable "
        "(always: localhost, 127.0.0.1)",
    )
    p.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    p.add_argument("--force", action="store_true", help="overwrite existing files")


def main(args: argparse.Namespace) -> int:
    try:
        written = make_certs(args.dir, hosts=args.host, days=args.days, force=args.force)
    except (CertError, ValueError, OSError) as e:
        print(f"graphmpc certs: {e}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    print(f"graphmpc certs: use --secure {args.dir} (keys are mode 0600; keep ca.key offline)")
    return 0


def make_certs(
    directory: str | Path, *, hosts: Sequence[str] = (), days: int = 365, force: bool = False
) -> list[Path]:
    """Write the CA, service and role certificates; returns the files written."""
    openssl = shutil.which("openssl")
    if openssl is None:
        raise CertError("the openssl command is not installed (Debian: apt-get install openssl)")
    if days < 1:
        raise ValueError("--days must be >= 1")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    names = ["ca", SERVICE_CN, *ROLE_CERTS]
    existing = [out / f"{n}.pem" for n in names if (out / f"{n}.pem").exists()]
    if existing and not force:
        raise ValueError(f"{existing[0]} exists (use --force to overwrite)")
    san = _san(["localhost", "127.0.0.1", *hosts])
    with tempfile.TemporaryDirectory() as tmp:
        run = _runner(openssl, Path(tmp))
        ca_key, ca_pem = out / "ca.key", out / "ca.pem"
        _key(run, ca_key)
        run(
            "req", "-x509", "-new", "-key", str(ca_key), "-sha256", "-days", str(days),
            "-subj", "/CN=graphmpc-ca", "-out", str(ca_pem),
            "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign",
        )  # fmt: skip
        written = [ca_pem, ca_key]
        leaves = [(SERVICE_CN, f"subjectAltName={san}\nextendedKeyUsage=serverAuth,clientAuth")]
        leaves += [(role, "extendedKeyUsage=clientAuth") for role in ROLE_CERTS]
        for cn, ext in leaves:
            key, pem = out / f"{cn}.key", out / f"{cn}.pem"
            _key(run, key)
            csr = Path(tmp) / f"{cn}.csr"
            run("req", "-new", "-key", str(key), "-subj", f"/CN={cn}", "-out", str(csr))
            extfile = Path(tmp) / f"{cn}.ext"
            extfile.write_text(
                "basicConstraints=critical,CA:FALSE\n"
                "keyUsage=critical,digitalSignature,keyEncipherment\n" + ext + "\n"
            )
            run(
                "x509", "-req", "-in", str(csr), "-CA", str(ca_pem), "-CAkey", str(ca_key),
                "-CAcreateserial", "-CAserial", str(Path(tmp) / "ca.srl"), "-days", str(days),
                "-sha256", "-extfile", str(extfile), "-out", str(pem),
            )  # fmt: skip
            written += [pem, key]
    return written


def _san(hosts: Sequence[str]) -> str:
    entries: list[str] = []
    for h in dict.fromkeys(hosts):  # keep order, drop duplicates
        if not h or any(c in h for c in ",\n=/"):
            raise ValueError(f"--host {h!r}: not a host name or IP address")
        try:
            ipaddress.ip_address(h)
            entries.append(f"IP:{h}")
        except ValueError:
            entries.append(f"DNS:{h}")
    return ",".join(entries)


def _key(run, path: Path) -> None:
    # P-256: supported by rustls (zenoh's TLS), small and fast to make.
    run("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(path))
    os.chmod(path, 0o600)


def _runner(openssl: str, cwd: Path):
    def run(*argv: str) -> None:
        proc = subprocess.run(
            [openssl, *argv], cwd=cwd, capture_output=True, text=True, timeout=60, check=False
        )
        if proc.returncode != 0:
            raise CertError(f"openssl {argv[0]} failed: {proc.stderr.strip()[:500]}")

    return run
