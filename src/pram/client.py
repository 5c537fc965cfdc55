"""A small client of `pram serve` (standard library only)."""
from __future__ import annotations

import json
import mimetypes
import secrets
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from . import PramError


class ServiceError(PramError):
    """An answer other than 2xx: its HTTP status, the service's error kind and Retry-After."""

    def __init__(self, status: int, kind: str, detail: str, retry_after: float | None = None):
        super().__init__(f"{status} {kind}: {detail}")
        self.status, self.kind, self.detail, self.retry_after = status, kind, detail, retry_after


def encode_multipart(fields: dict[str, str], files: dict[str, tuple[str, bytes]]) -> tuple[bytes, str]:
    boundary = "pram-" + secrets.token_hex(12)
    out = []
    for k, v in fields.items():
        out += [f"--{boundary}\r\n".encode(), f'Content-Disposition: form-data; name="{k}"\r\n\r\n'.encode(),
                str(v).encode(), b"\r\n"]
    for k, (filename, data) in files.items():
        ctype = mimetypes.guess_type(filename)[0] or "application/octet-stream"
        safe = filename.replace('"', "_").replace("\r", "_").replace("\n", "_")
        out += [f"--{boundary}\r\n".encode(),
                f'Content-Disposition: form-data; name="{k}"; filename="{safe}"\r\n'.encode(),
                f"Content-Type: {ctype}\r\n\r\n".encode(), data, b"\r\n"]
    out.append(f"--{boundary}--\r\n".encode())
    return b"".join(out), f"multipart/form-data; boundary={boundary}"


class PramClient:
    def __init__(self, url: str, token: str | None = None, timeout: float = 120.0):
        self.url = url.rstrip("/")
        self.token = token
        self.timeout = timeout

    def _request(self, method: str, path: str, body: bytes | None = None,
                 content_type: str | None = None) -> Any:
        req = urllib.request.Request(self.url + path, data=body, method=method)
        if content_type:
            req.add_header("Content-Type", content_type)
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                data = r.read()
                ctype = r.headers.get("Content-Type", "")
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                d = json.loads(raw)
                kind, detail = d.get("error", "error"), d.get("detail", "")
            except (ValueError, AttributeError):
                kind, detail = "error", raw.decode(errors="replace")[:200].strip()
            ra = e.headers.get("Retry-After") if e.headers else None
            raise ServiceError(e.code, kind, detail, float(ra) if ra and ra.replace(".", "").isdigit() else None
                               ) from None
        except (urllib.error.URLError, OSError) as e:
            reason = getattr(e, "reason", e)
            raise PramError(f"cannot reach {self.url}: {reason}") from None
        return json.loads(data) if "json" in ctype else data.decode()

    def localize(self, image: Path | str | bytes, camera, map: str | None = None, name: str = "image") -> dict:
        """POST /v1/localize. `image` a path or encoded bytes; `camera` a Camera or 'MODEL W H PARAMS...'."""
        return self._post_image("/v1/localize", image, camera, map, name, {})

    def track(self, track: str, image: Path | str | bytes, camera, map: str | None = None, reset: bool = False,
              name: str = "image") -> dict:
        """POST /v1/track: the next frame of the stream `track` (the service keeps one Tracker per id;
        reset: start the track again). The answer has `mode` (tracked / relocalized / lost)."""
        return self._post_image("/v1/track", image, camera, map, name, {"track": track, "reset": "1" if reset else "0"})

    def _post_image(self, path: str, image: Path | str | bytes, camera, map: str | None, name: str,
                    extra: dict[str, str]) -> dict:
        if isinstance(image, (str, Path)):
            p = Path(image)
            if not p.is_file():
                raise PramError(f"image not found: {p}")
            data, name = p.read_bytes(), p.name
        else:
            data = bytes(image)
        if hasattr(camera, "params"):  # full float precision: Camera.line() rounds to 6 decimals
            camera = f"{camera.model} {camera.width} {camera.height} " + " ".join(repr(float(v)) for v in camera.params)
        cam = str(camera)
        fields = {"camera": cam, **extra}
        if map:
            fields["map"] = map
        body, ctype = encode_multipart(fields, {"image": (name, data)})
        return self._request("POST", path, body, ctype)

    def maps(self) -> list[dict]:
        return self._request("GET", "/v1/maps")["maps"]

    def health(self) -> dict:
        return self._request("GET", "/healthz")

    def reload(self, name: str) -> dict:
        return self._request("POST", f"/v1/maps/{urllib.request.quote(name, safe='')}/reload", b"")

    def metrics(self) -> str:
        return self._request("GET", "/metrics")


def pose_line(name: str, answer: dict) -> str:
    """The pose-file line `name qw qx qy qz tx ty tz` of a successful answer (as pram.posefile writes)."""
    return name + " " + " ".join(f"{v:.10f}" for v in (*answer["qvec"], *answer["tvec"]))
