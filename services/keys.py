"""`hoi keys`: the admin commands for the job service's tenants and their API keys (services/auth.py keeps them).

Apart from auth so that building hoi's command line imports neither FastAPI nor Redis (half a second at every `hoi`
command): auth, which the gateway's routes depend on, is imported when a keys command runs.
"""
from __future__ import annotations

import datetime as dt
import json


def _redis_errors(cmd):
    def run(args) -> int:
        import redis

        from .settings import settings

        try:
            return cmd(args)
        except redis.RedisError as e:
            raise RuntimeError(f"Redis at HOI_REDIS_URL={settings().redis_url}: {e}") from None
    return run


def _or_default(limit) -> str:
    return "default" if limit is None else str(limit)


def _cmd_create(args) -> int:
    from . import auth

    key = auth.create(args.name, args.grant, args.jobs_in_flight, args.frames_per_day)
    print(f"tenant {args.name} created; its API key (shown only now, only its SHA-256 is kept):\n{key}")
    return 0


def _cmd_list(args) -> int:
    from . import auth

    rows = auth.tenants()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("no tenants")
    for r in rows:
        created = dt.datetime.fromtimestamp(r["created"], dt.timezone.utc).isoformat(timespec="seconds")
        print(f"{r['name']:<24} key {r['key_id']}…  created {created}  jobs in flight "
              f"{_or_default(r['jobs_in_flight'])}  frames/day {_or_default(r['frames_per_day'])}  "
              f"grants {' '.join(r['grants'])}")
    return 0


def _cmd_revoke(args) -> int:
    from . import auth

    if not auth.revoke(args.name):
        raise ValueError(f"no tenant {args.name!r}")
    print(f"tenant {args.name}: key revoked")
    return 0


def add_commands(sub, bench) -> None:
    from hoi.cli import whole_number

    _limit = whole_number("a limit", 1)  # 0 or less would let the tenant submit nothing
    k = sub.add_parser("keys", help="API keys of the job service's tenants (admin; talks to HOI_REDIS_URL)",
                       description="Each tenant has one API key, stored as its SHA-256 in Redis (HOI_REDIS_URL). "
                       "Clients send it as 'Authorization: Bearer KEY' on every /v1 request.")
    ks = k.add_subparsers(dest="keys", required=True)
    c = ks.add_parser("create", help="make a tenant and print its key (once)")
    c.add_argument("name", help="tenant name: a-z 0-9 _ -")
    c.add_argument("--grant", action="append", default=[], metavar="PREFIX",
                   help="also let it read s3:// input under this key prefix of the bucket (repeatable; its own "
                        "uploads/NAME/ is always granted)")
    c.add_argument("--jobs-in-flight", type=_limit, help="its limit of queued + running jobs "
                   "(default HOI_TENANT_JOBS_IN_FLIGHT)")
    c.add_argument("--frames-per-day", type=_limit, help="its limit of frames per UTC day "
                   "(default HOI_TENANT_FRAMES_PER_DAY)")
    c.set_defaults(func=_redis_errors(_cmd_create))
    ls = ks.add_parser("list", help="tenants, with a key id (the digest's start), never the key")
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=_redis_errors(_cmd_list))
    rv = ks.add_parser("revoke", help="delete a tenant's key; it stops working at once")
    rv.add_argument("name")
    rv.set_defaults(func=_redis_errors(_cmd_revoke))
