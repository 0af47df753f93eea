"""Session fixtures shared by every test module: small synthetic worlds built once.

Each fixture imports its producer lazily, so a module's tests never depend on code
they do not use. Real-data fixtures skip when ../shared/realdata is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# MODEST_BENCH_SHARED: a shared/ folder elsewhere (a git worktree has none beside it)
SHARED = Path(os.environ.get("MODEST_BENCH_SHARED", ROOT.parent / "shared"))
REALDATA = SHARED / "realdata"
AUTHORS_SNAPSHOT = SHARED / "thirdparty" / "modest-1c088fd.tar.gz"

# numba caches compiled kernels next to the sources; keep test runs from fighting over them
os.environ.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba_cache"))


@pytest.fixture(scope="session")
def realdata() -> Path:
    if not REALDATA.is_dir():
        pytest.skip("../shared/realdata is absent")
    return REALDATA


@pytest.fixture(scope="session")
def authors_repo(tmp_path_factory) -> Path:
    """The MODEST authors' repository snapshot, unpacked once a session (1.4 MB); its code
    runs beside ours in tests and is never copied into the project."""
    import tarfile

    if not AUTHORS_SNAPSHOT.is_file():
        pytest.skip(f"{AUTHORS_SNAPSHOT} is absent")
    out = tmp_path_factory.mktemp("authors")
    with tarfile.open(AUTHORS_SNAPSHOT) as tar:
        try:
            tar.extractall(out, filter="data")
        except TypeError:  # Python < 3.10.12 has no extraction filters
            tar.extractall(out)
    roots = [p.parent for p in out.rglob("data_preprocessing")]
    assert roots, "the snapshot has no data_preprocessing/"
    return roots[0]


@pytest.fixture(scope="session")
def tiny_lyft_raw(tmp_path_factory) -> Path:
    from modest_bench.synth import generate

    return generate(tmp_path_factory.mktemp("raw") / "lyft", preset="tiny", fmt="lyft", seed=0)


@pytest.fixture(scope="session")
def tiny_nuscenes_raw(tmp_path_factory) -> Path:
    from modest_bench.synth import generate

    return generate(tmp_path_factory.mktemp("raw") / "nuscenes", preset="tiny", fmt="nuscenes", seed=0)


@pytest.fixture(scope="session")
def tiny_lyft_data(tmp_path_factory, tiny_lyft_raw) -> Path:
    from modest_bench.converters.lyft import convert_lyft

    out = tmp_path_factory.mktemp("data") / "lyft"
    convert_lyft(tiny_lyft_raw, out, workers=1)
    return out


@pytest.fixture(scope="session")
def tiny_nuscenes_data(tmp_path_factory, tiny_nuscenes_raw) -> Path:
    from modest_bench.converters.nuscenes import convert_nuscenes

    out = tmp_path_factory.mktemp("data") / "nuscenes"
    convert_nuscenes(tiny_nuscenes_raw, out, workers=1)
    return out


@pytest.fixture(scope="session")
def tiny_lyft_pp(tiny_lyft_data) -> Path:
    """tiny_lyft_data with DATA/pp_score/ computed (train split)."""
    from modest_bench.reference.pp_score import compute_pp_scores

    compute_pp_scores(tiny_lyft_data, split="train", workers=1)
    return tiny_lyft_data


@pytest.fixture(scope="session")
def tiny_lyft_seeds(tmp_path_factory, tiny_lyft_pp) -> Path:
    from modest_bench.reference.seeds import generate_seeds

    out = tmp_path_factory.mktemp("seeds") / "modest"
    generate_seeds(tiny_lyft_pp, out, variant="modest", workers=1)
    return out
