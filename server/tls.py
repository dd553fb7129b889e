"""TLS on both transports, from the settings: ``LCD_TLS_CERT`` + ``LCD_TLS_KEY``, and ``LCD_TLS_CLIENT_CA`` for mutual TLS.

With a certificate and key, REST (uvicorn) and gRPC (grpc.aio) serve TLS on their usual ports
and plain text is refused there; with a client CA as well, both require a client certificate
signed by it. :func:`load` reads and checks the files once, at start-up, before anything binds:
a file that is missing or unreadable, a key that does not belong to the certificate, or a CA
file without a certificate stops the service with a message that names the file and the
setting. Health checks that cannot present a client certificate (a kubelet, a compose
healthcheck) use the plain ``LCD_HEALTH_PORT`` (``/healthz`` and ``/readyz`` only).
"""

from __future__ import annotations

import ssl
from dataclasses import dataclass
from pathlib import Path

from .settings import Settings


class TLSError(RuntimeError):
    """The TLS settings cannot be used; the message names the file and the setting."""


@dataclass(frozen=True)
class TLS:
    """Checked TLS material: the PEM bytes of the certificate chain, the key and the client CA (None: no mutual TLS)."""

    cert_file: Path
    key_file: Path
    client_ca_file: Path | None
    cert: bytes
    key: bytes
    client_ca: bytes | None

    @property
    def mutual(self) -> bool:
        return self.client_ca is not None

    def uvicorn(self) -> dict:
        """uvicorn.Config keyword arguments."""
        out = {"ssl_certfile": str(self.cert_file), "ssl_keyfile": str(self.key_file)}
        if self.client_ca_file is not None:
            out.update(ssl_ca_certs=str(self.client_ca_file), ssl_cert_reqs=ssl.CERT_REQUIRED)
        return out

    def grpc_credentials(self):
        """``grpc.ssl_server_credentials`` of the same material."""
        import grpc

        return grpc.ssl_server_credentials([(self.key, self.cert)], root_certificates=self.client_ca, require_client_auth=self.mutual)


def _read(path: Path, setting: str) -> bytes:
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise TLSError(f"{setting}: {path} does not exist") from None
    except OSError as exc:
        raise TLSError(f"{setting}: cannot read {path} ({exc.strerror or exc})") from None
    if b"-----BEGIN" not in data:
        raise TLSError(f"{setting}: {path} is not a PEM file")
    return data


def load(settings: Settings) -> TLS | None:
    """The TLS material of the settings, checked (see the module docstring), or None when TLS is off."""
    cert, key, ca = settings.tls_cert, settings.tls_key, settings.tls_client_ca
    if cert is None and key is None:
        if ca is not None:
            raise TLSError("LCD_TLS_CLIENT_CA is set but LCD_TLS_CERT and LCD_TLS_KEY are not: mutual TLS needs the server's certificate and key")
        return None
    if cert is None or key is None:
        raise TLSError(f"TLS needs both LCD_TLS_CERT and LCD_TLS_KEY; only {'LCD_TLS_CERT' if cert else 'LCD_TLS_KEY'} is set")
    cert_pem, key_pem = _read(cert, "LCD_TLS_CERT"), _read(key, "LCD_TLS_KEY")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        ctx.load_cert_chain(str(cert), str(key))
    except ssl.SSLError as exc:
        raise TLSError(f"LCD_TLS_CERT {cert} and LCD_TLS_KEY {key} cannot be used together ({exc.reason or exc}): is the key the certificate's?") from None
    ca_pem = None
    if ca is not None:
        ca_pem = _read(ca, "LCD_TLS_CLIENT_CA")
        try:
            ctx.load_verify_locations(str(ca))
        except ssl.SSLError as exc:
            raise TLSError(f"LCD_TLS_CLIENT_CA {ca} holds no usable CA certificate ({exc.reason or exc})") from None
    return TLS(Path(cert), Path(key), None if ca is None else Path(ca), cert_pem, key_pem, ca_pem)
