"""TLS for remote dask clusters: a small JSON config turned into a :class:`distributed.Security`.

The local cluster the service starts listens on 127.0.0.1 only and needs no
TLS. A scheduler on another machine (``--scheduler tls://HOST:PORT``) should
run with distributed's TLS, and every party (client, scheduler, workers)
presents a certificate signed by the cluster's own CA (mutual TLS). The config
file given with ``--tls-config FILE`` is one JSON object::

    {
      "ca_file": "ca.pem",          # the cluster CA certificate (PEM)
      "cert": "node-cert.pem",      # this party's certificate, signed by the CA
      "key": "node-key.pem",        # its private key
      "require_encryption": true    # optional, default true: refuse plain tcp://
    }

Relative paths are taken relative to the config file's folder.
``deploy/tls/make-certs.sh`` makes a CA, one certificate and this file.
"""

from __future__ import annotations

import ssl
from pathlib import Path

from depfusion.storage.config import ConfigError
from depfusion.storage.jsonfile import read_json

__all__ = ["TLSConfigError", "load_security", "is_secure", "protocol_for", "address_for"]

_FILE_FIELDS = ("ca_file", "cert", "key")
_OPTIONAL_FIELDS = ("require_encryption",)


class TLSConfigError(ConfigError):
    """A TLS config (or a scheduler address) that cannot be used; names the file, field and value."""


def load_security(path):
    """The :class:`distributed.Security` described by the JSON TLS config ``path``.

    The same certificate and key are used for the client, scheduler and worker
    roles, so one config serves ``depfusion run``, ``dask scheduler`` and
    ``dask worker`` alike (each may also have its own certificate from the same CA).

    Parameters
    ----------
    path : str or Path
        JSON object with ``ca_file``, ``cert``, ``key`` (paths, relative to the
        config's folder) and optional ``require_encryption`` (bool, default true).

    Returns
    -------
    distributed.Security

    Raises
    ------
    TLSConfigError
        The file is missing or not JSON, a field is missing, unknown or of the
        wrong type, a named file does not exist, or the certificate, key and
        CA cannot be loaded together (e.g. a key that does not match the
        certificate). The message names the file, the field and the value.
    """
    from distributed import Security

    path = Path(path)
    data = read_json(path, TLSConfigError, "TLS config file")
    if not isinstance(data, dict):
        raise TLSConfigError(f"{path}: (top level) = {type(data).__name__}: must be a JSON object with ca_file, cert, key")
    unknown = sorted(set(data) - set(_FILE_FIELDS) - set(_OPTIONAL_FIELDS))
    if unknown:
        raise TLSConfigError(
            f"{path}: {unknown[0]} = {data[unknown[0]]!r}: unknown field; "
            f"expected {', '.join(_FILE_FIELDS + _OPTIONAL_FIELDS)}"
        )
    files = {}
    for field in _FILE_FIELDS:
        if field not in data:
            raise TLSConfigError(f"{path}: {field} = (missing): a path to a PEM file is required")
        value = data[field]
        if not isinstance(value, str) or not value:
            raise TLSConfigError(f"{path}: {field} = {value!r}: must be a non-empty path string")
        resolved = Path(value).expanduser()
        if not resolved.is_absolute():
            resolved = path.resolve().parent / resolved
        if not resolved.is_file():
            raise TLSConfigError(f"{path}: {field} = {value!r}: file {resolved} does not exist")
        files[field] = str(resolved)
    require = data.get("require_encryption", True)
    if not isinstance(require, bool):
        raise TLSConfigError(f"{path}: require_encryption = {require!r}: must be true or false")

    security = Security(
        require_encryption=require,
        tls_ca_file=files["ca_file"],
        tls_client_cert=files["cert"],
        tls_client_key=files["key"],
        tls_scheduler_cert=files["cert"],
        tls_scheduler_key=files["key"],
        tls_worker_cert=files["cert"],
        tls_worker_key=files["key"],
    )
    # Load the CA, then the certificate and key, now, so a bad file is reported
    # here and not as a connection failure later.
    try:
        ssl.create_default_context(cafile=files["ca_file"])
    except ssl.SSLError as exc:
        raise TLSConfigError(f"{path}: ca_file = {data['ca_file']!r}: not a PEM CA certificate: {exc}") from None
    try:
        security.get_connection_args("client")
    except ssl.SSLError as exc:
        raise TLSConfigError(
            f"{path}: cert/key = {data['cert']!r}/{data['key']!r}: cannot load the certificate and key "
            f"(not PEM, or a key that does not match the certificate): {exc}"
        ) from None
    except OSError as exc:  # pragma: no cover - is_file() passed, so only permissions
        raise TLSConfigError(f"{path}: (files) = {exc.filename!r}: cannot be read: {exc.strerror}") from None
    return security


def is_secure(security) -> bool:
    """Whether ``security`` (a :class:`distributed.Security` or None) turns TLS on."""
    return security is not None and bool(getattr(security, "tls_ca_file", None))


def protocol_for(security) -> str:
    """``"tls://"`` when ``security`` turns TLS on, else ``"tcp://"`` (e.g. for LocalCluster's ``protocol=``)."""
    return "tls://" if is_secure(security) else "tcp://"


def address_for(address: str, security=None) -> str:
    """The scheduler address to connect to, in the form ``security`` needs.

    ``HOST:PORT`` gets the scheme (``tls://`` with TLS on, else ``tcp://``);
    ``tcp://HOST:PORT`` becomes ``tls://HOST:PORT`` when TLS is on (a TLS
    scheduler refuses plain connections). Other schemes pass unchanged.

    Raises
    ------
    TLSConfigError
        ``address`` is empty, or is ``tls://`` with no TLS config given.
    """
    if not isinstance(address, str) or not address.strip():
        raise TLSConfigError(f"command line: --scheduler = {address!r}: must be tcp://HOST:PORT or tls://HOST:PORT")
    address = address.strip()
    secure = is_secure(security)
    if "://" not in address:
        return protocol_for(security) + address
    scheme, rest = address.split("://", 1)
    if scheme == "tcp" and secure:
        return "tls://" + rest
    if scheme == "tls" and not secure:
        raise TLSConfigError(
            f"command line: --scheduler = {address!r}: a tls:// scheduler needs --tls-config FILE (CA, certificate, key)"
        )
    return address
