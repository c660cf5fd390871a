from __future__ import annotations

import pytest

from marl_hss_sumo.sumo import network as road
from marl_hss_sumo.sumo.locate import import_sumolib

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def net():
    built = road.build_network()
    return import_sumolib().net.readNet(str(built.net_file), withInternal=True)


def _route_length(net, edges):
    """Length along the lanes a car drives, internal junction lanes included."""
    total = 0.0
    lanes = [net.getEdge(e).getLanes() for e in edges]
    for i, edge in enumerate(edges):
        lane = lanes[i][-1] if edge == road.MERGE else lanes[i][0]
        total += lane.getLength()
        if i + 1 < len(edges):
            conns = [c for c in lane.getOutgoing() if c.getTo().getID() == edges[i + 1]]
            assert conns, f"no connection {edge} -> {edges[i + 1]}"
            via = conns[0].getViaLaneID()
            total += net.getLane(via).getLength() if via else 0.0
    return total


def test_main_route_and_sections_have_the_paper_lengths(net):
    assert _route_length(net, [road.MAIN_IN, road.MERGE, road.MAIN_OUT]) == pytest.approx(1420.0, abs=0.5)
    assert net.getEdge(road.MAIN_IN).getLength() == pytest.approx(320.0, abs=0.5)
    assert net.getEdge(road.MERGE).getLength() == pytest.approx(100.0, abs=0.5)
    assert net.getEdge(road.MAIN_OUT).getLength() == pytest.approx(1000.0, abs=0.5)
    assert net.getEdge(road.RAMP_IN).getLength() == pytest.approx(220.0, abs=0.5)
    # the converging section: 100 m along x, 100.26 m of arc (a 6.5 m cosine shift)
    assert net.getEdge(road.RAMP_MERGE).getLength() == pytest.approx(100.26, abs=0.5)


def test_lane_counts_widths_and_speed_limit(net):
    counts = {
        e: net.getEdge(e).getLaneNumber() for e in (road.MAIN_IN, road.MERGE, road.MAIN_OUT, road.RAMP_IN)
    }
    assert counts == {road.MAIN_IN: 1, road.MERGE: 2, road.MAIN_OUT: 1, road.RAMP_IN: 1}
    for edge in net.getEdges():
        for lane in edge.getLanes():
            assert lane.getWidth() == pytest.approx(4.0)
            assert lane.getSpeed() == pytest.approx(30.0)


def test_acceleration_lane_is_rightmost_and_ends_at_420(net):
    accel = net.getLane(road.ACCEL_LANE)
    assert accel.getIndex() == 0
    end_x, end_y = accel.getShape()[-1]
    assert end_x == pytest.approx(420.0, abs=0.5) and end_y == pytest.approx(road.ACCEL_LANE_Y)
    assert accel.getOutgoing() == []  # a dead end
    main = net.getLane(f"{road.MERGE}_1")
    assert main.getShape()[0][1] == pytest.approx(road.MAIN_LANE_Y)


def test_ramp_joins_the_acceleration_lane_tangentially(net):
    shape = net.getEdge(road.RAMP_MERGE).getLanes()[0].getShape()
    (x0, y0), (x1, y1) = shape[-2], shape[-1]
    assert x1 == pytest.approx(320.0, abs=0.5) and y1 == pytest.approx(road.ACCEL_LANE_Y, abs=0.01)
    assert abs((y1 - y0) / (x1 - x0)) < 0.01  # tangent at the join
    straight = net.getEdge(road.RAMP_IN).getLanes()[0].getShape()
    assert straight[0][1] == straight[-1][1]


def test_ramp_reaches_the_main_road_only_through_the_acceleration_lane(net):
    ramp_lane = net.getEdge(road.RAMP_MERGE).getLanes()[0]
    assert [c.getToLane().getID() for c in ramp_lane.getOutgoing()] == [road.ACCEL_LANE]
    into_main_out = {
        c.getFromLane().getID() for lane in net.getEdge(road.MERGE).getLanes() for c in lane.getOutgoing()
    }
    assert into_main_out == {f"{road.MERGE}_1"}
    assert [c.getToLane().getID() for c in net.getLane(f"{road.MAIN_IN}_0").getOutgoing()] == [
        f"{road.MERGE}_1"
    ]


def test_network_is_cached_by_inputs_and_version():
    first = road.build_network()
    second = road.build_network()
    assert second.from_cache and second.net_file == first.net_file
    assert first.sumo_version in first.net_file.name


def test_copies_refuse_an_input_that_names_elements_they_would_share(tmp_path):
    nodes = tmp_path / "onramp.nod.xml"
    nodes.write_text('<nodes>\n    <node id="a" x="0" y="0" type="priority"/>\n</nodes>\n')
    assert 'id="a"' in road._copied(nodes, copies=2) and 'id="c1_a"' in road._copied(nodes, copies=2)
    nodes.write_text("<nodes>\n    <node id='a' x='0' y='0' type='priority'/>\n</nodes>\n")
    assert "id='c1_a'" in road._copied(nodes, copies=2)
    for shared in ('tl="signal"', "tl='signal'"):
        nodes.write_text(f'<nodes>\n    <node id="a" x="0" y="0" type="traffic_light" {shared}/>\n</nodes>\n')
        with pytest.raises(road.SumoError, match=r"tl=.*extend sumo/network.py"):
            road._copied(nodes, copies=2)
    edges = tmp_path / "onramp.edg.xml"
    edges.write_text('<edges>\n    <roundabout nodes="a b" edges="e f"/>\n</edges>\n')
    with pytest.raises(road.SumoError, match=r"nodes="):
        road._copied(edges, copies=2)


def test_spaced_copies_move_every_coordinate_of_a_copy_and_nothing_else(tmp_path):
    nodes = tmp_path / "onramp.nod.xml"
    nodes.write_text('<nodes>\n    <node id="a" x="5" y="-1.5" shape="1,2 3,4.5,7"/>\n</nodes>\n')
    assert road._copied(nodes, copies=2, spacing=0.0) == road._copied(nodes, copies=2)  # the env's network
    spaced = road._copied(nodes, copies=3, spacing=10.0)
    assert '<node id="a" x="5" y="-1.5" shape="1,2 3,4.5,7"/>' in spaced  # copy 0 as the XML has it
    assert '<node id="c1_a" x="5" y="-11.5" shape="1,-8.0000 3,-5.5000,7"/>' in spaced  # 10 m to the right
    assert '<node id="c2_a" x="5" y="-21.5" shape="1,-18.0000 3,-15.5000,7"/>' in spaced
    built = road.build_network(copies=2, spacing=10.0)
    assert built.net_file != road.build_network(copies=2).net_file  # cached apart from the env's
    # one copy: no gap to make
    assert road.build_network(copies=1, spacing=10.0).net_file == road.build_network().net_file
