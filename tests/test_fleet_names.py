"""Robot and host names checked where they are configured (review of issue 37, finding 16): a
reserved robot name in fleet.robots once crash-looped the router (robot_key raised at its
start), and `htnlift certs` made certificates for names the bus cannot carry."""

from __future__ import annotations

import pytest

from htnlift.common.config import ConfigError, load_config
from htnlift.stack.certs import CertError, make_certificates


@pytest.mark.parametrize(
    "env",
    [
        {"HTNLIFT_FLEET__ROBOTS": "robot1,svc"},
        {"HTNLIFT_FLEET__ROBOTS": "fleet"},
        {"HTNLIFT_FLEET__ROBOTS": "a/b"},
        {"HTNLIFT_ROBOT": "r*"},
        {"HTNLIFT_FLEET__HOSTS": "stack one"},
        {"HTNLIFT_AUTH__LEARN": "operator,-x"},
    ],
)
def test_bad_fleet_and_auth_names_are_a_configuration_error(env):
    with pytest.raises(ConfigError, match="name"):
        load_config(None, env=env)


def test_good_names_load():
    cfg = load_config(None, env={"HTNLIFT_FLEET__ROBOTS": "robot1,robot-2", "HTNLIFT_AUTH__RESET": "*,operator"})
    assert cfg.fleet.robots == ["robot1", "robot-2"] and cfg.auth.reset == ["*", "operator"]


def test_certs_refuses_reserved_robot_names(tmp_path):
    with pytest.raises(CertError, match="reserved"):
        make_certificates(tmp_path, ["stack"], ["svc"])
    assert not list(tmp_path.iterdir())  # refused before anything was made
