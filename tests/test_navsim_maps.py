"""The nuPlan GeoPackage reader on the fixture maps (real nuScenes lanes in nuPlan's layers, tests/navsim_fixtures.py)."""

from __future__ import annotations

import json
import sqlite3
import struct

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon

from fte_pipeline.scene.datatypes import MapLayer
from fte_pipeline.sources.base import SourceError
from fte_pipeline.sources.gpkg import GeoPackage, _wkb_of, lonlat_to_utm, transform, utm_to_lonlat
from fte_pipeline.sources.nuplan_map import LAYER_COLUMNS, MAP_LOCATIONS, clear_cache, load_map, map_file, read_map

from navsim_fixtures import FID_BASE, NUSCENES, SCENES, SCHEMA, build_map, write_gpkg
from fte_pipeline.sources.navsim_log import read_log
from fte_pipeline.sources.scenarionet import ScenarioNetAdapter

SG = "sg-one-north"


@pytest.fixture
def fixture(navsim_fixture):
    return navsim_fixture


@pytest.fixture(scope="module")
def sg_rows():
    name = next(n for n, v in SCENES.items() if v[0] == SG)
    _, epsg, offset, speed = SCENES[name]
    return build_map(ScenarioNetAdapter().load(NUSCENES / "scenarionet" / name), epsg, np.asarray(offset), speed).rows


def test_utm_matches_pyproj_to_the_nanometre():
    pyproj = pytest.importorskip("pyproj")
    rng = np.random.default_rng(0)
    for epsg, lon0, lat0 in ((32648, 103.79, 1.30), (32619, -71.05, 42.35), (32611, -115.17, 36.11), (32617, -79.95, 40.41), (32755, 147.0, -42.0)):
        lon, lat = lon0 + rng.uniform(-0.3, 0.3, 500), lat0 + rng.uniform(-0.3, 0.3, 500)
        east, north = pyproj.Transformer.from_crs(4326, epsg, always_xy=True).transform(lon, lat)
        e, n = lonlat_to_utm(lon, lat, epsg)
        assert np.abs(e - east).max() < 1e-6 and np.abs(n - north).max() < 1e-6
        back = utm_to_lonlat(e, n, epsg)
        assert np.abs(back[0] - lon).max() < 1e-10 and np.abs(back[1] - lat).max() < 1e-10
    with pytest.raises(ValueError, match="unsupported"):
        transform(np.zeros((1, 2)), 3857, 32648)


def test_fixture_gpkg_is_read_alike_by_gdal(fixture):
    raw = pytest.importorskip("pyogrio.raw")
    pyogrio = pytest.importorskip("pyogrio")
    path = map_file(fixture.maps_root, SG)
    layers = {str(name) for name, _ in pyogrio.list_layers(path)}
    assert layers == set(SCHEMA)
    gpkg = GeoPackage(path)
    for layer, columns in LAYER_COLUMNS.items():
        ours = gpkg.read(layer, columns)
        meta, fids, geometry, fields = raw.read(path, layer=layer, return_fids=True)
        assert np.array_equal(np.asarray(fids, dtype=np.int64), ours.fids), layer
        assert meta["crs"].upper() == "EPSG:4326" == f"EPSG:{ours.epsg}"
        gdal = shapely.from_wkb(geometry)
        assert all(a.equals_exact(b, 1e-12) for a, b in zip(gdal, ours.geometries)), layer
        for c in columns:
            theirs = list(fields[list(meta["fields"]).index(c)])
            assert [None if v is None else v for v in ours.columns[c]] == [None if (v is None or v != v) else type(o)(v) if o is not None else v
                                                                          for v, o in zip(theirs, ours.columns[c])], (layer, c)
    gpkg.close()


def test_crs_comes_from_the_file(fixture, tmp_path):
    path = map_file(fixture.maps_root, SG)
    nmap = read_map(path, SG)
    assert nmap.epsg == 32648
    db = sqlite3.connect(path)
    assert db.execute("SELECT value FROM meta WHERE key='projectedCoordSystem'").fetchone()[0] == "epsg:32648"
    db.close()
    # the same file told to project into UTM 11N: the coordinates follow the file, not an assumption
    moved = tmp_path / "map.gpkg"
    moved.write_bytes(path.read_bytes())
    db = sqlite3.connect(moved)
    db.execute("UPDATE meta SET value='EPSG:32611' WHERE key='projectedCoordSystem'")
    db.commit()
    db.close()
    other = read_map(moved, SG)
    assert other.epsg == 32611 and abs(other.baselines[0][0, 0] - nmap.baselines[0][0, 0]) > 1e5
    db = sqlite3.connect(moved)
    db.execute("UPDATE meta SET value='utm zone 48' WHERE key='projectedCoordSystem'")
    db.commit()
    db.close()
    with pytest.raises(SourceError, match="projectedCoordSystem") as err:
        read_map(moved, SG)
    assert str(moved) in str(err.value)


def test_the_seven_fixture_invariants_hold(fixture):
    """Spec §7.1: what nuplan-devkit relies on, checked through our reader."""
    nmap = read_map(map_file(fixture.maps_root, SG), SG)
    lanes = np.flatnonzero(~nmap.is_connector)
    conns = np.flatnonzero(nmap.is_connector)
    lookup = nmap.block_lookup()
    # 1 + 2: ids are FIDs, every connector runs from its exit lane's end to its entry lane's start (<= 0.3 m)
    for c in conns:
        (exit_lane,), (entry_lane,) = nmap.predecessors[c], nmap.successors[c]
        assert np.hypot(*(nmap.baselines[c][0] - nmap.baselines[exit_lane][-1])) <= 0.3
        assert np.hypot(*(nmap.baselines[c][-1] - nmap.baselines[entry_lane][0])) <= 0.3
        # 3: the connector's roadblock connector joins the exit lane's and the entry lane's roadblocks
        rc = lookup[nmap.roadblock_ids[c]]
        assert nmap.block_is_connector[rc]
        assert [str(nmap.block_ids[b]) for b in nmap.block_predecessors[rc]] == [nmap.roadblock_ids[exit_lane]]
        assert [str(nmap.block_ids[b]) for b in nmap.block_successors[rc]] == [nmap.roadblock_ids[entry_lane]]
    # 4: every logged route id and traffic-light id exists, routes alternate roadblock / connector
    for log in fixture.logs:
        for frame in read_log(log)[:3]:
            if frame["map_location"] != SG:
                continue
            kinds = [bool(nmap.block_is_connector[lookup[r]]) for r in frame["roadblock_ids"]]
            assert all(a != b for a, b in zip(kinds, kinds[1:]))
            assert {str(c) for c, _ in frame["traffic_lights"]} <= {str(nmap.lane_ids[c]) for c in conns}
    # 5: roadblocks contain their lanes, intersections cover the connectors
    for b in np.flatnonzero(~nmap.block_is_connector):
        poly = nmap.block_polygons[b]
        assert all(poly.buffer(0.05).contains(Polygon(nmap.polygons[i])) for i in nmap.block_lanes[b])
    junctions = shapely.union_all([g for _, layer, g in nmap.areas if layer == MapLayer.INTERSECTION])
    assert all(junctions.buffer(0.05).contains(Point(nmap.baselines[c][len(nmap.baselines[c]) // 2])) for c in conns)
    # 6: FIDs distinct across layers
    ids = [int(x) for x in nmap.lane_ids] + [int(x) for x in nmap.block_ids] + [int(a) for a, _, _ in nmap.areas]
    assert len(ids) == len(set(ids))
    # 7: the version index names all four locations
    index = json.loads((fixture.maps_root / "nuplan-maps-v1.0.json").read_text())
    assert set(index) == set(MAP_LOCATIONS)
    assert len(lanes) > 100 and len(conns) > 100


def test_map_data_is_nuplan_drivable_area_with_speed_limits(fixture):
    nmap = load_map(fixture.maps_root, SG)
    m = nmap.map_data()
    assert set(np.unique(m.area_layers)) <= {int(MapLayer.ROADBLOCK), int(MapLayer.INTERSECTION), int(MapLayer.CARPARK_AREA), int(MapLayer.CROSSWALK)}
    assert not set(map(str, m.area_ids)) & {str(b) for b, c in zip(nmap.block_ids, nmap.block_is_connector) if c}  # no RC polygons
    lanes, conns = ~m.lane_is_intersection, m.lane_is_intersection
    assert np.allclose(m.lane_speed_limits[lanes], SCENES["sd_nuscenes_v1.0-mini_scene-0061.pkl"][3])
    assert np.isnan(m.lane_speed_limits[conns]).any() and np.isfinite(m.lane_speed_limits[conns]).any()
    # neighbours from lane_group_fid + lane_index (smaller index = further left)
    left = np.flatnonzero(m.lane_left_neighbors >= 0)
    assert len(left) > 0
    index = nmap.lane_lookup()
    for i in left:
        j = int(m.lane_left_neighbors[i])
        a, b = index[str(m.lane_ids[i])], index[str(m.lane_ids[j])]
        assert nmap.roadblock_ids[a] == nmap.roadblock_ids[b] and nmap.lane_index[b] == nmap.lane_index[a] - 1
    assert load_map(fixture.maps_root, SG) is nmap  # decoded once per process
    clear_cache()
    assert load_map(fixture.maps_root, SG) is not nmap


def test_broken_maps_fail_naming_file_and_field(tmp_path, sg_rows):
    path = tmp_path / "map.gpkg"
    for layer in ("lane_group_connectors", "meta", "gen_lane_connectors_scaled_width_polygons"):
        write_gpkg(path, sg_rows, omit=(layer,))
        with pytest.raises(SourceError) as err:
            read_map(path, SG)
        assert err.value.field == layer and str(path) in str(err.value) and "missing" in str(err.value)
    rows = {k: list(v) for k, v in sg_rows.items()}
    fid, geom, values = rows["lanes_polygons"][3]
    rows["lanes_polygons"][3] = (fid, geom, {**values, "lane_group_fid": None})
    write_gpkg(path, rows)
    with pytest.raises(SourceError, match="expected an integer FID") as err:
        read_map(path, SG)
    assert err.value.field == "lanes_polygons.lane_group_fid"
    rows["lanes_polygons"][3] = (fid, geom, {**values, "lane_fid": fid + 1})
    write_gpkg(path, rows)
    with pytest.raises(SourceError) as err:
        read_map(path, SG)
    assert err.value.field == "lanes_polygons.lane_fid"
    rows = {k: list(v) for k, v in sg_rows.items()}
    rows["baseline_paths"] = [r for r in rows["baseline_paths"] if r[2]["lane_fid"] != FID_BASE["lanes_polygons"] + 1]
    write_gpkg(path, rows)
    with pytest.raises(SourceError, match="no baseline path") as err:
        read_map(path, SG)
    with pytest.raises(SourceError, match="unknown map location"):
        load_map(tmp_path, "us-pa-pittsburgh-hank")
    (tmp_path / "broken.gpkg").write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(SourceError, match="not a readable GeoPackage"):
        GeoPackage(tmp_path / "broken.gpkg")


def test_geometry_header_variants():
    wkb = shapely.to_wkb(Point(1.0, 2.0), byte_order=1)
    plain = b"GP\x00\x01" + struct.pack("<i", 4326) + wkb
    xyz = b"GP\x00" + bytes([0x01 | (2 << 1)]) + struct.pack("<i", 4326) + struct.pack("<6d", 1, 1, 2, 2, 0, 0) + wkb
    assert _wkb_of(plain, "f", "l") == wkb and _wkb_of(xyz, "f", "l") == wkb
    assert _wkb_of(b"GP\x00" + bytes([0x01 | 0x10]) + struct.pack("<i", 4326), "f", "l") is None
    with pytest.raises(SourceError, match="GP"):
        _wkb_of(b"XX\x00\x01" + struct.pack("<i", 4326) + wkb, "f", "l")
    with pytest.raises(SourceError, match="envelope"):
        _wkb_of(b"GP\x00" + bytes([0x01 | (6 << 1)]) + struct.pack("<i", 4326) + wkb, "f", "l")
