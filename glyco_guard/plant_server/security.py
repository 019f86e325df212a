"""The virtual DCS's side of OPC UA security: its own certificate, a folder of trusted client
certificates, and SecurityPolicy None only when asked for (and then said loudly).

Offered: Basic256Sha256 and Aes256Sha256RsaPss, both SignAndEncrypt. A client whose certificate is
not in the trust folder (or whose URI does not match its certificate, or whose key usages are
wrong) is refused at CreateSession with BadCertificateUntrusted / BadCertificateUriInvalid /
BadCertificateUseNotAllowed (asyncua's CertificateValidator, TRUSTED_VALIDATION)."""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from asyncua import ua
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

from plant_gateway.certs import certificate_uri, fingerprint

SECURE = (ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
          ua.SecurityPolicyType.Aes256Sha256RsaPss_SignAndEncrypt)
_log = logging.getLogger("glyco_guard.plant_server")


class SecurityError(ValueError):
    """The server's security settings cannot be used (missing files, no trust folder)."""


@dataclass(frozen=True)
class ServerSecurity:
    cert: Path | None
    key: Path | None
    trust_dir: Path | None
    allow_insecure: bool = False

    def check(self) -> None:
        if self.cert is None or self.key is None:
            if not self.allow_insecure:
                raise SecurityError("--cert and --key are required (SignAndEncrypt); make them with "
                                    "`glyco-guard opcua cert --out DIR --name dcs`")
            return
        for flag, p in (("--cert", self.cert), ("--key", self.key)):
            if not Path(p).is_file():
                raise SecurityError(f"{flag} {p}: no such file")
        if self.trust_dir is None or not Path(self.trust_dir).is_dir():
            raise SecurityError(f"--trust-dir {self.trust_dir}: a folder of trusted client "
                                "certificates (DER or PEM) is required")
        if certificate_uri(self.cert) is None:
            raise SecurityError(f"--cert {self.cert}: no application URI in its SubjectAltName")

    @property
    def describe(self) -> dict:
        """What the log and the start line say (paths and fingerprints only, never key material)."""
        policies = ["Basic256Sha256/SignAndEncrypt", "Aes256Sha256RsaPss/SignAndEncrypt"] \
            if self.cert else []
        return {"policies": policies + (["None"] if self.allow_insecure else []),
                "certificate": str(self.cert) if self.cert else None,
                "fingerprint": fingerprint(self.cert) if self.cert else None,
                "trust_dir": str(self.trust_dir) if self.trust_dir else None,
                "allow_insecure": self.allow_insecure}

    async def apply(self, server) -> None:
        self.check()
        policies = list(SECURE) if self.cert else []
        if self.allow_insecure:
            policies.append(ua.SecurityPolicyType.NoSecurity)
            _log.warning("INSECURE: --allow-insecure offers SecurityPolicy None: anyone on the "
                         "network can read the plant and write its setpoint unauthenticated")
        server.set_security_policy(policies)
        if self.cert:
            await server.load_certificate(str(self.cert))
            await server.load_private_key(str(self.key))
            await server.set_application_uri(certificate_uri(self.cert))
            store = TrustStore([Path(self.trust_dir)], [])
            await store.load()
            server.set_certificate_validator(CertificateValidator(
                CertificateValidatorOptions.TRUSTED_VALIDATION | CertificateValidatorOptions.PEER_CLIENT,
                store))
