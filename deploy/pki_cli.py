"""``lcv pki init DIR --robots r0,r1``: identities for a secured swarm (see transport/pki.py)."""

from __future__ import annotations

from lcv.keys import check_name
from lcv.transport import pki


def cmd_pki(args) -> int:
    robots = [check_name(r.strip(), "robot id") for r in args.robots.split(",") if r.strip()]
    hosts = tuple(h.strip() for h in args.world_host.split(",") if h.strip())
    made = pki.init(args.dir, robots, days=args.days, hosts=hosts)
    print(f"{args.dir}: made {', '.join(made) if made else 'nothing (every identity exists)'}")
    print(f"  identities: {', '.join(pki.identities(args.dir))}")
    print(f"  give each participant only its own folder (--identity {args.dir}/NAME); keep ca.key off the robots")
    return 0


def register(sub) -> None:
    p = sub.add_parser("pki", help="make identities (certificate authority, one key pair per participant)")
    psub = p.add_subparsers(dest="pki_command", required=True, metavar="ACTION")
    i = psub.add_parser("init", help="make (or complete) the identities of a swarm in DIR")
    i.add_argument("dir", metavar="DIR")
    i.add_argument("--robots", required=True, metavar="IDS", help="comma-separated robot ids, e.g. r0,r1")
    i.add_argument(
        "--world-host",
        default="localhost,127.0.0.1",
        metavar="HOSTS",
        help="names and addresses the world is reached at (default localhost,127.0.0.1)",
    )
    i.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    i.set_defaults(func=cmd_pki)
