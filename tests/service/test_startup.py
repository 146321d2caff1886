"""The lifespan refuses to start on a missing, invalid or corrupt bundle, naming the file."""

import shutil

import pytest

from larpose.errors import BundleError, ChecksumMismatch
from service.settings import DEFAULT_BUNDLE_DIR, Settings
from tests.service.conftest import make_settings, running_app

pytestmark = pytest.mark.anyio


async def _start(settings):
    async with running_app(settings):
        pytest.fail("the app started")


async def test_refuses_checksum_mismatch(tiny_bundle, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    with open(bundle / "refine_step.onnx", "r+b") as f:
        f.seek(1000)
        byte = f.read(1)
        f.seek(1000)
        f.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(ChecksumMismatch) as info:
        await _start(make_settings(bundle))
    assert info.value.path == bundle / "refine_step.onnx"


async def test_refuses_missing_graph(tiny_bundle, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    (bundle / "apr.onnx").unlink()
    with pytest.raises(BundleError, match="listed in manifest.json but missing") as info:
        await _start(make_settings(bundle))
    assert info.value.path == bundle / "apr.onnx"


async def test_refuses_invalid_manifest(tiny_bundle, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    (bundle / "manifest.json").write_text("{ not json")
    with pytest.raises(BundleError, match="invalid JSON at line 1") as info:
        await _start(make_settings(bundle))
    assert info.value.path == bundle / "manifest.json"


async def test_refuses_missing_folder(tmp_path):
    with pytest.raises(BundleError, match="bundle folder does not exist") as info:
        await _start(make_settings(tmp_path / "absent"))
    assert info.value.path == tmp_path / "absent"


def test_default_bundle_is_the_committed_one(monkeypatch):
    monkeypatch.delenv("LARPOSE_BUNDLE_DIR", raising=False)
    assert Settings().bundle_dir == DEFAULT_BUNDLE_DIR
    assert DEFAULT_BUNDLE_DIR.parts[-2:] == ("service", "default_bundle")


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("LARPOSE_BUNDLE_DIR", str(tmp_path))
    monkeypatch.setenv("LARPOSE_PORT", "9123")
    monkeypatch.setenv("LARPOSE_WORKERS", "4")
    monkeypatch.setenv("LARPOSE_BENCHMARK_TOKEN", "t")
    settings = Settings()
    assert (settings.bundle_dir, settings.port, settings.workers) == (tmp_path, 9123, 4)
    assert settings.benchmark_token.get_secret_value() == "t" and "t'" not in repr(settings)
    assert Settings(workers=4, threads=None).intra_op_threads() >= 1
    assert Settings(threads=3).intra_op_threads() == 3
    monkeypatch.setattr("service.settings.psutil.cpu_count", lambda logical=True: 8)
    assert [Settings(workers=w).intra_op_threads() for w in (1, 2, 4, 8)] == [7, 3, 1, 1]  # a core left over
    monkeypatch.setattr("service.settings.psutil.cpu_count", lambda logical=True: 2)
    assert Settings().intra_op_threads() == 1
    assert not Settings(host="0.0.0.0").is_loopback() and Settings(host="::1").is_loopback()
