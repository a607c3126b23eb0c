"""Every service setting, from environment variables (one object; `Settings()` reads them)."""
from __future__ import annotations

from functools import lru_cache

from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def _env(*names: str):
    return AliasChoices(*names)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HOI_", populate_by_name=True)

    redis_url: str = Field("redis://127.0.0.1:6379/0", validation_alias=_env("HOI_REDIS_URL", "REDIS_URL"))
    s3_endpoint_url: str | None = Field(None, validation_alias=_env("HOI_S3_ENDPOINT_URL", "S3_ENDPOINT_URL"))
    # presigned URLs are signed for this endpoint: the address users reach, when the workers reach S3 by another
    s3_public_endpoint_url: str | None = Field(None, validation_alias=_env("HOI_S3_PUBLIC_ENDPOINT_URL",
                                                                          "S3_PUBLIC_ENDPOINT_URL"))
    s3_bucket: str = Field("hoi", validation_alias=_env("HOI_S3_BUCKET", "S3_BUCKET"))
    # None: boto3's usual chain (environment, ~/.aws, instance role)
    s3_access_key: str | None = Field(None, validation_alias=_env("HOI_S3_ACCESS_KEY", "AWS_ACCESS_KEY_ID"))
    s3_secret_key: str | None = Field(None, validation_alias=_env("HOI_S3_SECRET_KEY", "AWS_SECRET_ACCESS_KEY"))
    s3_region: str = Field("us-east-1", validation_alias=_env("HOI_S3_REGION", "AWS_DEFAULT_REGION"))
    # the web page fetches artifacts through presigned URLs from its own origin: the bucket's CORS rule allows these
    s3_cors_origins: str = Field("*", description="comma-separated origins allowed to GET the bucket's objects "
                                 "from a browser (bucket CORS, set at start); empty: leave the bucket's CORS alone")

    chunk_size: int = Field(32, ge=1, description="core frames per chunk")
    max_upload_mb: float = Field(2048, gt=0, description="largest accepted upload")
    presign_seconds: int = Field(3600, ge=1, description="lifetime of artifact URLs")
    task_time_limit: int = Field(3600, ge=1, description="seconds a chunk task may run before it is killed")
    task_max_retries: int = Field(2, ge=0)
    retry_backoff: float = Field(2.0, ge=0, description="seconds before the first retry; doubles each time")
    metrics_port: int = Field(0, ge=0, description="worker metrics port; 0: none")
    cache_dir: str | None = Field(None, description="where workers keep the input files they fetched, each process "
                                  "in a folder of its own (hoi-cache-PID); default: the system's temporary "
                                  "directory")
    cache_jobs: int = Field(4, ge=1, description="a worker keeps the inputs of this many recent jobs")
    decoded_cache_mb: float = Field(512, ge=0, description="memory a worker process keeps decoded input frames "
                                    "and masks in, for its next chunks (0: decode every time)")
    transfer_threads: int = Field(8, ge=1, description="parallel S3 transfers per process")
    models_dir: str | None = Field(None, description="the weights this worker has, one file or directory each "
                                   "(`hoi models pull NAME DIR`); a job naming others is refused at submission")
    one_thread: bool = Field(True, description="limit OpenCV, BLAS and torch (the splat's "
                                                  "training too) to one thread per worker process")

    # -- authentication, tenants, and the bounds on what a request may cost (the gateway refuses before the work) --
    auth: bool = Field(True, description="API keys (`hoi keys create`) on every /v1 route; off only where this says "
                       "so (HOI_AUTH=off, which `hoi stack up` sets for local work): every caller is then the tenant "
                       "'local', granted s3://BUCKET/uploads/, without tenant limits")
    allowed_hosts: str = Field("", description="comma-separated host names the gateway answers for (a request's "
                               "Host, its port aside; '*': any). Empty: any while API keys are on, and only this "
                               "machine's own names (localhost, 127.0.0.1, ::1) while HOI_AUTH is off, since a page "
                               "on another site that rebinds its name to this machine could use the keyless API "
                               "from the user's browser")
    tenant_jobs_in_flight: int = Field(4, ge=1, description="a tenant's queued and running jobs at most (429 beyond); "
                                       "`hoi keys create --jobs-in-flight` sets one tenant's")
    tenant_frames_per_day: int = Field(100_000, ge=1, description="frames a tenant may submit per UTC day (429 "
                                       "beyond, Retry-After: the next midnight); `--frames-per-day` sets one tenant's")
    s3_input_max_objects: int = Field(50_000, ge=1, description="objects an s3:// input may hold (its bytes: "
                                      "max_upload_mb), counted by listing before anything is downloaded")
    max_json_mb: float = Field(16, gt=0, description="a JSON body, meta.json or camera.json, counted as it arrives")
    max_field_kb: float = Field(64, gt=0, description="a multipart field that is not a file (prompt, config, ...)")
    max_archive_members: int = Field(50_000, ge=1, description="files and folders in an uploaded archive")
    max_unpacked_mb: float = Field(4096, gt=0, description="bytes an archive unpacks to, counted as it is extracted")
    max_frame_pixels: int = Field(4096 * 4096, ge=1, description="width x height of a frame or mask, read from its "
                                  "header before it is decoded")
    max_frames: int = Field(10_000, ge=1, description="frames in one job")
    max_prompt_chars: int = Field(1000, ge=1, description="characters of the prompt")
    max_json_depth: int = Field(32, ge=2, description="nesting of any JSON the gateway reads")
    # at most the pipeline's own bounds (PipelineConfig.validate), which every run checks
    max_window: int = Field(30, ge=1, le=64, description="upper bound of the config field 'window'")
    max_chunk_size: int = Field(1024, ge=1, description="upper bound of 'chunk_size'")
    max_dilation: int = Field(64, ge=0, le=64, description="upper bound of the config field 'occluder_dilation'")
    max_recon_iterations: int = Field(30_000, ge=1, description="upper bound of reconstruction 'iterations'")
    max_recon_crop: int = Field(512, ge=16, description="upper bound of reconstruction 'crop'")

    def input_limits(self):
        """These bounds, as the data contract's reader takes them."""
        from hoi.contract import Limits

        return Limits(max_frames=self.max_frames, max_frame_pixels=self.max_frame_pixels,
                      max_prompt_chars=self.max_prompt_chars, max_json_depth=self.max_json_depth,
                      max_json_bytes=int(self.max_json_mb * 2 ** 20), setting_prefix="HOI_")

    # -- faults: no stranded job, outages answered with 503 (README, "When something fails") --------------------
    # A job ends (or moves on) within about lease_seconds + 2 * reaper_seconds of its worker dying or of Redis or S3
    # coming back, plus the time to run the chunk again.
    lease_seconds: float = Field(10, gt=0, description="a running chunk's lease; its worker renews it every third "
                                 "of this, and the reaper queues again a chunk whose lease ran out")
    reaper_seconds: float = Field(2, gt=0, description="how often the reaper (in the gateway) looks for stranded "
                                  "chunks and jobs")
    ingest_timeout: float = Field(60, gt=0, description="a job whose gateway stored none of its input for this long "
                                  "(it died mid-upload) is failed by the reaper")
    outage_seconds: float = Field(60, ge=0, description="how long a chunk keeps retrying while S3 or Redis is "
                                  "unreachable before that counts as one of its failed attempts")
    redis_retries: int = Field(8, ge=0, description="retries of a Redis command while Redis is unreachable "
                               "(backoff 0.1 s doubling to 1 s: about 5 s)")
    redis_timeout: float = Field(5, gt=0, description="seconds a Redis connect or reply may take")
    s3_connect_timeout: float = Field(3, gt=0, description="seconds an S3 connect may take")
    s3_read_timeout: float = Field(20, gt=0, description="seconds an S3 reply to a worker may take")
    gateway_s3_timeout: float = Field(5, gt=0, description="seconds an S3 reply to the gateway may take; it is not "
                                      "retried: the gateway answers 503 with Retry-After, well within a client's "
                                      "timeout")
    retry_after: int = Field(5, ge=1, description="Retry-After of a 503 while Redis or S3 is unreachable")


@lru_cache
def settings() -> Settings:
    return Settings()
