import re
import signal
import subprocess
import sys

from app.remote.client import RemoteEngine
from tests.cli import run_cli
from tests.policy.conftest import observation
from tests.remote.conftest import client_cfg


def test_serve_command_serves_until_ctrl_c(remote_cfg, tmp_path):
    ckpt = remote_cfg.policy.checkpoint_dir
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--bind", "127.0.0.1:0", "--set", f"policy.checkpoint_dir={ckpt}",
         "--set", f"policy.tokenizer_dir={ckpt}/tokenizer", "--set", "uad.num_urgent=2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        m = re.search(r"on 127\.0\.0\.1:(\d+), no token", line)
        assert m, line + proc.stderr.read() if proc.poll() is not None else line
        client = RemoteEngine(client_cfg(remote_cfg, f"127.0.0.1:{m.group(1)}")).connect()
        try:
            handle = client.start_chunk(observation())
            assert handle.wait_all(timeout=60).shape == (50, 7) and handle.num_urgent == 2
        finally:
            client.close()
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0 and "server stopped" in out, err


def test_tune_u_writes_an_overlay(remote_cfg, tmp_path):
    ckpt = remote_cfg.policy.checkpoint_dir
    out = tmp_path / "tuned.yaml"
    proc = run_cli("tune-u", "--output", out, "--trials", "2", "--set", f"policy.checkpoint_dir={ckpt}",
                   "--set", f"policy.tokenizer_dir={ckpt}/tokenizer")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "U=1: mean tail blocking" in proc.stdout and out.exists()
    from app.config import load_config

    assert load_config(out).uad.num_urgent >= 1
