import json
from pathlib import Path

from sfmap_format.tiles import TileSet, tile_bounds, tile_key

CORPUS = Path(__file__).resolve().parents[1] / "spec" / "conformance"


def test_tile_key_lies_inside_its_bounds():
    for lat, lon in ((48.137, 11.575), (-33.86, 151.21), (0.0, 0.0), (64.1, -21.9)):
        for zoom in (0, 10, 18):
            min_lat, min_lon, max_lat, max_lon = tile_bounds(tile_key(lat, lon, zoom))
            assert min_lat <= lat <= max_lat and min_lon <= lon <= max_lon
    assert tile_key(48.137, 11.575, 0) == "0/0/0"


def test_tiles_near_finds_the_tile_and_its_neighbours():
    tileset = TileSet.from_dict(json.loads((CORPUS / "tiles" / "valid.sfmap-tiles.json")
                                           .read_text()))
    tile = tileset.tiles[0]
    lat = (tile.extent[0] + tile.extent[2]) / 2
    lon = (tile.extent[1] + tile.extent[3]) / 2
    assert tileset.tiles_near(lat, lon) == [tile]
    min_lat, min_lon, max_lat, max_lon = tile_bounds(tile.key)
    east_neighbour_lon = max_lon + (max_lon - min_lon) / 2
    assert tileset.tiles_near(lat, east_neighbour_lon) == [tile]
    assert tileset.tiles_near(lat, max_lon + 3 * (max_lon - min_lon)) == []
