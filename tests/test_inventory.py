"""The lab inventory: the example parses, every mistake names its file and key, a resolved copy
reads back the same, and the lab in a box gets ports of its own."""

from __future__ import annotations

from pathlib import Path

import pytest

from lcv import inventory, tasks
from lcv.deploy import lab
from lcv.errors import ConfigError
from tests.helpers import cli

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "lab.toml"


def test_the_example_inventory_is_the_papers_lab():
    inv = inventory.load(EXAMPLE)
    assert inv.task == "antipodal-lab" and inv.ids == ("r0", "r1")
    assert [r.body for r in inv.robots] == ["omni1", "omni2"]
    assert all(r.driver.kind == "ros2" and r.driver.drive == "omni" and r.max_speed_mps == 0.1 for r in inv.robots)
    assert inv.robot("r1").driver.topic == "/omni2/cmd_vel" and inv.robot("r1").driver.message == "Twist"
    assert inv.mocap.flip == "xy" and inv.geofence_m == 1.2 and inv.world_listen.endswith(":7448")
    lab.check_inventory(inv, tasks.make("antipodal-lab", {}))
    assert inv.host("omni1").address == "omni1.local" and inv.host("omni2").user == "lab"
    assert inv.deploy.swarm == "lab" and inv.world_address == "192.168.10.5"
    assert {h: [r.id for r in rs] for h, rs in inv.robots_on().items()} == {"omni1": ["r0"], "omni2": ["r1"]}


@pytest.mark.parametrize(
    "text,error",
    [
        (
            'task = "antipodal-lab"\n[[robots]]\nid = "r0"\nmax_sped_mps = 1\n',
            "unknown key 'max_sped_mps'.*max_speed_mps",
        ),
        ('[[robots]]\nid = "r0"\n[robots.driver]\nkind = "ros"\n', r"robots\[0\].driver.kind: 'ros' is not one of"),
        ('[[robots]]\nid = "r0"\n[robots.driver]\nkind = "ros2"\ntopic = "cmd_vel"\n', "absolute ROS topic"),
        ('[[robots]]\nid = "r0"\n[[robots]]\nid = "r0"\n', "share the id 'r0'"),
        ('[[robots]]\nid = "a"\nbody = "x"\n[[robots]]\nid = "b"\nbody = "x"\n', "share the body 'x'"),
        ('[[robots]]\nid = "r0"\nmax_speed_mps = -1\n', r"max_speed_mps: must be > 0"),
        ('[mocap]\nflip = "z"\n[[robots]]\nid = "r0"\n', "flip"),
        (
            '[mocap]\nsystem = "vicn"\n[[robots]]\nid = "r0"\n',
            r"mocap.system: 'vicn' is not one of optitrack, vicon, qualisys, vrpn, mock, ros2_pose, "
            r"ros2_odometry \(did you mean 'vicon'\?\)",
        ),
        (
            '[[robots]]\nid = "r0"\n[lab_sim]\nevents = [{ at_s = 1, robot = "r9", kind = "occlude" }]\n',
            "'r9' is not a robot",
        ),
        ('task = "antipodal-lab"\n', r"no \[\[robots\]\]"),
        ('[[robots]]\nid = "r 0"\n', "r 0"),
        ('[[robots]]\nid = "r0"\n[robots.driver]\nkind = "crazyflie"\n', "needs its radio uri"),
        ('[[robots]]\nid = "r0"\n[hosts.h1]\nadress = "10.0.0.2"\n', "hosts.h1: unknown key 'adress'.*address"),
        ('[[robots]]\nid = "r0"\n[hosts.h1]\nport = 70000\n', "70000 is not a TCP port"),
        ('[world]\nlisten = "tls/0.0.0.0"\n[[robots]]\nid = "r0"\n', r"world.listen .*tls/HOST:PORT"),
        ('[[robots]]\nid = "r0"\n[hosts.h1]\ndir = "lcv; rm -rf ~"\n', r"hosts.h1.dir: .*plain path"),
        ('[[robots]]\nid = "r0"\n[deploy]\nswarm = "my lab"\n', "my lab"),
    ],
)
def test_mistakes_name_the_file_and_key(tmp_path, text, error):
    f = tmp_path / "lab.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=error) as e:
        inventory.load(f)
    assert str(f) in str(e.value)


def test_a_resolved_copy_reads_back_the_same_and_the_lab_gets_its_own_ports(tmp_path):
    inv = inventory.load(EXAMPLE)
    sim = lab.resolve(inv, lab_sim=True)
    routers = [r.driver.router for r in sim.robots]
    assert len(set(routers)) == 2 and all(r.startswith("tcp/127.0.0.1:") for r in routers)
    assert sim.mocap.system == "optitrack" and sim.mocap.hostname == "127.0.0.1"
    assert int(sim.mocap.settings["port_command"]) > 0
    path = lab.write_resolved(sim, tmp_path)
    back = inventory.load(path)
    assert back.to_json() == sim.to_json() and back.robot("r0").driver == sim.robot("r0").driver
    assert lab.resolve(inv, lab_sim=False) == inv
    assert lab.world_endpoint(inv, deployed=False) == "tcp/127.0.0.1:7448"
    assert lab.world_endpoint(inv, deployed=True) == "tcp/192.168.10.5:7448"
    deployed = lab.resolve(inv, lab_sim=True, deployed=True)  # fixed ports: the robots' copy stays right
    assert [r.driver.router for r in deployed.robots] == ["tcp/192.168.10.5:7450", "tcp/192.168.10.5:7451"]
    assert deployed.mocap.settings["port_command"] == "1510" and deployed == lab.resolve(inv, True, True)


def test_lcv_up_refuses_an_inventory_of_another_task_and_lab_sim_without_one(tmp_path):
    code, _, err = cli("up", "antipodal", "--inventory", str(EXAMPLE), "--out", str(tmp_path / "o"))
    assert code == 2 and "inventory of task antipodal-lab, not antipodal-v0" in err
    code, _, err = cli("up", "antipodal-lab", "--lab-sim", "--out", str(tmp_path / "p"))
    assert code == 2 and "--lab-sim needs a lab inventory" in err
    f = tmp_path / "three.toml"
    f.write_text('[[robots]]\nid = "a"\n[[robots]]\nid = "b"\n[[robots]]\nid = "c"\n')
    code, _, err = cli("up", "antipodal-lab", "--inventory", str(f), "--out", str(tmp_path / "q"))
    assert code == 2 and "names 3 robots; the scenario has robots = 2" in err
