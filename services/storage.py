"""S3-compatible object storage (boto3): the key layout of a job and the transfers.

jobs/{id}/input/meta.json, camera.json   the validated data-contract directory's job-wide files
jobs/{id}/input/packs/G.tar              its per-frame files (frame, masks, point cloud) of frames 8G .. 8G+7
                                         (a video arrives as frames/*.png); one object per 8 frames, not 4 per frame,
                                         because per-request cost, not bytes, dominates a local S3 endpoint
jobs/{id}/input/sequence.json            what the gateway learned validating it: size, frame count, file names
jobs/{id}/work/{motion,memory,masks,completed}/C.npz   what stage chunk C hands to the next stage (the memory
                                         task hands each chunk its own; per target in the multi-target layout;
                                         removed at the end)
jobs/{id}/output/                        completed.tar (completed/*.png), masks.tar (masks/amodal/*.png,
                                         masks/occlusion/*.png), completed.mp4; with a camera, object.ply,
                                         object.splat, turntable.mp4, reconstruction.json (a person with its body:
                                         avatar.npz, .ply, .splat, .mp4); several targets: each under splat/<name>/
jobs/{id}/manifest.json                  the durable record of the job
"""
from __future__ import annotations

import datetime as dt
import hashlib
import io
import os
import tarfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import boto3
import numpy as np
from botocore.config import Config
from botocore.exceptions import (
    ClientError,
    ConnectionClosedError,
    ConnectTimeoutError,
    EndpointConnectionError,
    ReadTimeoutError,
)

from .metrics import S3_BYTES
from .settings import Settings, settings


PACK_FRAMES = 8


def job_prefix(job_id: str) -> str:
    return f"jobs/{job_id}/"


def pack_key(job_id: str, group: int) -> str:
    return f"{job_prefix(job_id)}input/packs/{group:05d}.tar"


def pack_groups(frames: range) -> range:
    """The input packs holding `frames`."""
    if len(frames) == 0:
        return range(0)
    return range(frames.start // PACK_FRAMES, (frames.stop - 1) // PACK_FRAMES + 1)


def tar_files(root: Path, names: list[str]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as t:
        for n in names:
            t.add(root / n, arcname=n)
    return buf.getvalue()


def untar_files(data: bytes, root: Path) -> None:
    with tarfile.open(fileobj=io.BytesIO(data)) as t:
        t.extractall(root, filter="data")


def encode_npz(arrays: dict) -> bytes:
    """Not compressed: hand-offs are PNG bytes and 3x3 matrices, which zlib only makes slower to write and read."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def decode_npz(data: bytes) -> dict:
    with np.load(io.BytesIO(data)) as z:
        return {k: z[k] for k in z.files}


def _client(s: Settings, endpoint: str | None, read_timeout: float, attempts: int):
    """Short connect and read timeouts: a hanging S3 fails a call in seconds (a chunk retries it, the gateway answers
    503) instead of holding a worker or a gateway thread. Signature V4, which every region accepts (presigned URLs
    too: V2 is refused by newer regions)."""
    return boto3.client("s3", endpoint_url=endpoint, region_name=s.s3_region, aws_access_key_id=s.s3_access_key,
                        aws_secret_access_key=s.s3_secret_key,
                        config=Config(max_pool_connections=max(10, s.transfer_threads * 2), signature_version="s3v4",
                                      connect_timeout=s.s3_connect_timeout, read_timeout=read_timeout,
                                      retries={"total_max_attempts": attempts, "mode": "standard"}))


def unavailable(e: BaseException) -> bool:
    """S3 could not be reached or answered as a server in trouble (not: the request was wrong)."""
    if isinstance(e, (EndpointConnectionError, ConnectTimeoutError, ReadTimeoutError, ConnectionClosedError)):
        return True
    if isinstance(e, ClientError):
        status = e.response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0
        return status >= 500 or e.response.get("Error", {}).get("Code") in ("SlowDown", "ServiceUnavailable")
    return False


class Missing(KeyError):
    """An object that is not in the bucket. A KeyError, as a mapping's missing key is; its message is the plain
    sentence (KeyError's own str() quotes it, and a failed job's error would read as a repr)."""

    def __str__(self) -> str:
        return f"{self.args[0]} is not in the object store"


class Store:
    """One bucket. Every byte it moves is counted in hoi_s3_bytes_total (the benchmark's bytes per frame)."""

    def __init__(self, s: Settings | None = None, waited_on: bool = False):
        """waited_on: the gateway's, whose every call someone waits on: one attempt of HOI_GATEWAY_S3_TIMEOUT, so
        that a frozen S3 gets a 503 in seconds (a worker's four attempts of 20 s took 80 s, past a client's
        timeout)."""
        self.s = s or settings()
        self.bucket = self.s.s3_bucket
        timing = (self.s.gateway_s3_timeout, 1) if waited_on else (self.s.s3_read_timeout, 4)
        self.client = _client(self.s, self.s.s3_endpoint_url, *timing)
        self._presigner = _client(self.s, self.s.s3_public_endpoint_url or self.s.s3_endpoint_url, *timing)

    def ensure_bucket(self) -> None:
        """Create the bucket when it is missing (a fresh or restarted S3); the gateway and every worker call this
        at start."""
        try:
            self.client.head_bucket(Bucket=self.bucket)
        except ClientError as e:
            if unavailable(e):
                raise
            try:
                self.client.create_bucket(Bucket=self.bucket)
            except ClientError as e2:  # another process made it meanwhile
                if e2.response.get("Error", {}).get("Code") not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                    raise
        self.allow_browser_reads()

    def allow_browser_reads(self) -> None:
        """The bucket's CORS rule: browsers on HOI_S3_CORS_ORIGINS may GET objects through presigned URLs (the web
        page). MinIO's community server has no bucket CORS (NotImplemented) and answers every origin unless
        MINIO_API_CORS_ALLOW_ORIGIN says otherwise; a key without the permission leaves the bucket's rule as it is."""
        origins = [o.strip() for o in self.s.s3_cors_origins.split(",") if o.strip()]
        if not origins:
            return
        rule = {"AllowedOrigins": origins, "AllowedMethods": ["GET", "HEAD"], "AllowedHeaders": ["*"],
                "ExposeHeaders": ["Content-Length", "Content-Type", "ETag"], "MaxAgeSeconds": 3600}
        try:
            self.client.put_bucket_cors(Bucket=self.bucket, CORSConfiguration={"CORSRules": [rule]})
        except ClientError as e:
            import logging

            logging.getLogger(__name__).warning("bucket %s: CORS not set (%s); browsers fetch presigned URLs only "
                                                "if the S3 server allows their origin itself", self.bucket, e)

    def check(self) -> None:
        self.client.head_bucket(Bucket=self.bucket)

    def put(self, key: str, data: bytes, content_type: str = "application/octet-stream") -> None:
        self.client.put_object(Bucket=self.bucket, Key=key, Body=data, ContentType=content_type,
                               Metadata={"sha256": hashlib.sha256(data).hexdigest()})
        S3_BYTES.labels("out").inc(len(data))

    def upload_file(self, path: Path, key: str, content_type: str) -> None:
        """A large file, in parts where it needs them (boto3's managed transfer). A multipart ETag is no checksum
        of the content, so the object carries its SHA-256 as metadata."""
        h = hashlib.sha256()
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        self.client.upload_file(str(path), self.bucket, key,
                                ExtraArgs={"ContentType": content_type, "Metadata": {"sha256": h.hexdigest()}})
        S3_BYTES.labels("out").inc(path.stat().st_size)

    def get(self, key: str) -> bytes:
        try:
            data = self.client.get_object(Bucket=self.bucket, Key=key)["Body"].read()
        except ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("NoSuchKey", "404"):
                raise Missing(f"s3://{self.bucket}/{key}") from None
            raise
        S3_BYTES.labels("in").inc(len(data))
        return data

    def stat(self, key: str) -> tuple[int, str]:
        """Size and SHA-256 of one version of the object (one HEAD, so the two agree even while it is rewritten)."""
        head = self.client.head_object(Bucket=self.bucket, Key=key)
        return head["ContentLength"], head.get("Metadata", {}).get("sha256", "")

    def get_many(self, keys: list[str]) -> dict[str, bytes]:
        with ThreadPoolExecutor(self.s.transfer_threads) as pool:
            return dict(zip(keys, pool.map(self.get, keys)))

    def put_many(self, items: dict[str, bytes]) -> None:
        with ThreadPoolExecutor(self.s.transfer_threads) as pool:
            list(pool.map(lambda kv: self.put(*kv), items.items()))

    def download(self, keys_to_paths: dict[str, Path]) -> None:
        def one(item):  # write then rename: a reader never sees half a file
            key, path = item
            path.parent.mkdir(parents=True, exist_ok=True)
            part = path.with_name(f".{path.name}.part-{os.getpid()}-{threading.get_ident()}")
            part.write_bytes(self.get(key))
            os.replace(part, path)

        with ThreadPoolExecutor(self.s.transfer_threads) as pool:
            list(pool.map(one, keys_to_paths.items()))

    def pages(self, prefix: str, delimiter: str | None = None):
        """The listing of `prefix`, a page (up to 1,000 objects) at a time, so a caller can stop part way."""
        kw = {"Bucket": self.bucket, "Prefix": prefix, **({"Delimiter": delimiter} if delimiter else {})}
        while True:
            page = self.client.list_objects_v2(**kw)
            yield page
            if not page.get("IsTruncated"):
                return
            kw["ContinuationToken"] = page["NextContinuationToken"]

    def list(self, prefix: str) -> list[dict]:
        return [o for page in self.pages(prefix) for o in page.get("Contents", [])]

    def delete_prefix(self, prefix: str) -> None:
        keys = [o["Key"] for o in self.list(prefix)]
        for i in range(0, len(keys), 1000):
            done = self.client.delete_objects(Bucket=self.bucket,
                                              Delete={"Objects": [{"Key": k} for k in keys[i:i + 1000]], "Quiet": True})
            # a quiet delete answers 200 and lists only the keys it could not remove: that is a failure too, so the
            # caller (worker.settle) leaves the removal to the reaper instead of believing it done
            if done.get("Errors"):
                e = done["Errors"][0]
                raise RuntimeError(f"S3 kept {len(done['Errors'])} of the objects under {prefix} it was asked to "
                                   f"delete (first: {e.get('Key')}: {e.get('Code')} {e.get('Message')})")

    def presign(self, key: str) -> tuple[str, str]:
        """(URL, expiry time in ISO 8601 UTC)."""
        url = self._presigner.generate_presigned_url("get_object", Params={"Bucket": self.bucket, "Key": key},
                                                     ExpiresIn=self.s.presign_seconds)
        expires = dt.datetime.now(dt.timezone.utc) + dt.timedelta(seconds=self.s.presign_seconds)
        return url, expires.isoformat(timespec="seconds")


_shared: Store | None = None
_waited_on = False


def shared_store() -> Store:
    """The process's one Store (boto3 clients are thread-safe and pool their connections)."""
    global _shared
    if _shared is None:
        _shared = Store(waited_on=_waited_on)
    return _shared


def wait_less() -> None:
    """The gateway's start: from now on the process's Store is waited_on (every S3 call of the process, the
    manifests and clean-ups it shares with the workers' code included)."""
    global _shared, _waited_on
    _waited_on, _shared = True, None
