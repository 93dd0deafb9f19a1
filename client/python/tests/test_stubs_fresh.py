"""The committed stubs must be exactly what scripts/gen_stubs.py produces from the proto."""

import importlib.util
import sys
from pathlib import Path

PYTHON_ROOT = Path(__file__).resolve().parent.parent
COMMITTED = PYTHON_ROOT / "adapt2reward_client" / "_proto"


def _load_generator():
    path = PYTHON_ROOT / "scripts" / "gen_stubs.py"
    spec = importlib.util.spec_from_file_location("_a2r_gen_stubs", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_committed_stubs_are_fresh(tmp_path):
    gen = _load_generator()
    written = gen.generate(tmp_path)
    assert written, "the generator wrote nothing"
    stale = []
    for path in written:
        rel = path.relative_to(tmp_path)
        committed = COMMITTED / rel
        if not committed.is_file() or committed.read_bytes() != path.read_bytes():
            stale.append(str(rel))
    assert not stale, (
        f"stale generated stubs {stale}: run `python scripts/gen_stubs.py` in client/python "
        "and commit the result"
    )


def test_stubs_import_inside_package():
    from adapt2reward_client._proto.adapt2reward.v1 import reward_pb2, reward_pb2_grpc

    assert reward_pb2.DESCRIPTOR.name == "adapt2reward/v1/reward.proto"
    assert hasattr(reward_pb2_grpc, "RewardServiceStub")
