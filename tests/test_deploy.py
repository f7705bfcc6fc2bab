from pathlib import Path

import pytest
import zenoh

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


@pytest.mark.parametrize("path", sorted(DEPLOY.glob("*.json5")), ids=lambda p: p.name)
def test_deploy_configs_are_valid_zenoh_configs(path):
    conf = zenoh.Config.from_file(str(path))
    assert conf.get_json("mode").strip('"') in ("peer", "client", "router")
