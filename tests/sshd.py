"""SSH servers for the deploy tests: asyncssh's own server on 127.0.0.1 (commands run by a real
shell in a home folder of the test's; SFTP chrooted there), and OpenSSH's sshd for the network
namespace test. Both check the client's key and present a host key the test's known_hosts holds."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import asyncssh


def make_key(path: Path) -> asyncssh.SSHKey:
    key = asyncssh.generate_private_key("ssh-ed25519")
    key.write_private_key(str(path))
    os.chmod(path, 0o600)
    key.write_public_key(str(path) + ".pub")
    return key


@dataclass
class Server:
    port: int
    home: Path
    host_key: asyncssh.SSHKey

    def known_hosts_line(self, address: str = "127.0.0.1") -> str:
        return f"[{address}]:{self.port} {self.host_key.export_public_key().decode().strip()}\n"


class LoopbackSSH:
    """asyncssh servers on 127.0.0.1, on a thread with its own event loop; ``add`` one per host."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.servers: list = []
        self.procs: set = set()  # the sessions' shells still running

    def add(self, home: Path, authorized: Path) -> Server:
        home.mkdir(parents=True, exist_ok=True)
        host_key = asyncssh.generate_private_key("ssh-ed25519")

        async def handle(process):
            env = dict(os.environ, HOME=str(home))
            proc = await asyncio.create_subprocess_shell(
                process.command or "true",
                stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
                cwd=str(home),
                env=env,
                start_new_session=True,
            )
            self.procs.add(proc)

            async def feed():
                while data := await process.stdin.read(65536):
                    proc.stdin.write(data)
                    await proc.stdin.drain()
                proc.stdin.close()

            async def drain(src, dst):
                while data := await src.read(65536):
                    dst.write(data)

            feeding = asyncio.ensure_future(feed())
            await asyncio.gather(drain(proc.stdout, process.stdout), drain(proc.stderr, process.stderr))
            code = await proc.wait()
            feeding.cancel()
            self.procs.discard(proc)
            process.exit(code)

        async def start():
            return await asyncssh.listen(
                "127.0.0.1",
                0,
                server_host_keys=[host_key],
                authorized_client_keys=str(authorized),
                process_factory=handle,
                encoding=None,
                sftp_factory=lambda chan: asyncssh.SFTPServer(chan, chroot=str(home).encode()),
            )

        server = asyncio.run_coroutine_threadsafe(start(), self.loop).result(10)
        self.servers.append(server)
        port = server.sockets[0].getsockname()[1]
        return Server(port=port, home=home, host_key=host_key)

    def close(self):
        async def stop():
            for s in self.servers:
                s.close()
                await s.wait_closed()
            for proc in list(self.procs):  # a session still running: stop it and close its pipes
                with contextlib.suppress(ProcessLookupError):  # while the loop runs (else a warning
                    os.killpg(proc.pid, signal.SIGKILL)  # when the transport is collected later)
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(proc.wait(), 5)
                proc._transport.close()  # private, but the only way to close pipes a grandchild holds

        asyncio.run_coroutine_threadsafe(stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)


def sshd_config(folder: Path, address: str, port: int, authorized: Path) -> Path:
    """An OpenSSH sshd config of the test's own: its host key, key login for root only."""
    folder.mkdir(parents=True, exist_ok=True)
    host_key = folder / "ssh_host_ed25519_key"
    if not host_key.exists():
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(host_key)], check=True)
    conf = folder / "sshd_config"
    conf.write_text(
        f"ListenAddress {address}:{port}\nHostKey {host_key}\nPidFile {folder}/sshd.pid\n"
        f"AuthorizedKeysFile {authorized}\nPasswordAuthentication no\nKbdInteractiveAuthentication no\n"
        f"PermitRootLogin prohibit-password\nUsePAM no\nStrictModes no\nSubsystem sftp internal-sftp\n"
    )
    return conf
