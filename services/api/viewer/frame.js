// The map frame: metres, x right, y up, as every sonarmap route speaks it.
//
// Leaflet's latitude is the map's y and its longitude the map's x; the CRS (L.CRS.Simple with a scale of
// one pixel per map cell at zoom 0) flips y so that +y is up on screen. At zoom 0 one Leaflet tile of
// tile_cells pixels is exactly one server tile: Leaflet tile (i, j) is server tile (i, -j - 1).
// toLatLng / fromLatLng are the one place where the two meet; nothing else converts coordinates.

/* global L */

export function makeCrs(resolution_m) {
  const s = 1 / resolution_m;
  return L.extend({}, L.CRS.Simple, { transformation: L.transformation(s, 0, -s, 0), infinite: true });
}

export const frame = {
  /** Map metres -> Leaflet LatLng. */
  toLatLng(x_m, y_m) {
    return L.latLng(y_m, x_m);
  },
  /** Leaflet LatLng -> {x_m, y_m} map metres. */
  fromLatLng(latlng) {
    return { x_m: latlng.lng, y_m: latlng.lat };
  },
  /** Server tile (tx, ty) <-> Leaflet tile coordinates at zoom 0. */
  serverTile(coords) {
    return { tx: coords.x, ty: -coords.y - 1 };
  },
  /** Bounds in metres [x0, y0, x1, y1] -> L.LatLngBounds. */
  bounds(x0, y0, x1, y1) {
    return L.latLngBounds(frame.toLatLng(x0, y0), frame.toLatLng(x1, y1));
  },
};
