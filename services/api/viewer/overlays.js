// Layers drawn over the map tiles, each refreshed while it is shown: the costmap and the dynamic layer
// (npy through a palette into one canvas), and the wall segments (GeoJSON LineStrings in map metres).

/* global L */
import { frame } from './frame.js';
import { parseNpy } from './npy.js';
import { apiFetch } from './http.js';
import { paint, quantise } from './palette.js';

/** An L.ImageOverlay whose element is a <canvas> (positioned and scaled by Leaflet like an image). */
export const CanvasOverlay = L.ImageOverlay.extend({
  initialize(bounds, options) {
    L.ImageOverlay.prototype.initialize.call(this, document.createElement('canvas'), bounds, options);
  },
  _initImage() {
    const el = (this._image = this._url);
    L.DomUtil.addClass(el, 'leaflet-image-layer');
    if (this._zoomAnimated) L.DomUtil.addClass(el, 'leaflet-zoom-animated');
    if (this.options.className) L.DomUtil.addClass(el, this.options.className);
    el.onselectstart = L.Util.falseFn;
    el.onmousemove = L.Util.falseFn;
  },
  canvas() {
    return this._url;
  },
});

/** Throttles refresh(): at most one run in flight and one per intervalMs, the last request always served. */
class Refresher {
  constructor(intervalMs, run) {
    this.intervalMs = intervalMs;
    this.run = run;
    this.lastMs = -Infinity;
    this.timer = null;
    this.inflight = false;
    this.again = false;
  }

  request() {
    if (this.inflight) {
      this.again = true;
      return;
    }
    const waitMs = this.lastMs + this.intervalMs - performance.now();
    if (waitMs > 0) {
      if (this.timer === null) this.timer = setTimeout(() => { this.timer = null; this.request(); }, waitMs);
      return;
    }
    this.inflight = true;
    this.lastMs = performance.now();
    Promise.resolve(this.run()).finally(() => {
      this.inflight = false;
      if (this.again) {
        this.again = false;
        this.request();
      }
    });
  }
}

/**
 * A map-aligned raster (the costmap or the dynamic layer): url() gives the npy address, indices(npy) the
 * palette indices, table the palette. A 404 leaves it empty with a note (a map without a dynamic layer).
 */
export class RasterOverlay {
  constructor(map, { name, url, indices, table, pane, intervalMs, stats }) {
    this.map = map;
    this.name = name;
    this.url = url;
    this.indices = indices;
    this.table = table;
    this.stats = stats;
    this.layer = new CanvasOverlay(frame.bounds(0, 0, 1, 1), { pane, className: `sm-${name}` });
    this.etag = null;
    this.note = '';
    this.loads = 0;
    this.refresher = new Refresher(intervalMs, () => this._load());
    this.layer.on('add', () => this.refresh());
  }

  refresh() {
    if (this.map.hasLayer(this.layer)) this.refresher.request();
  }

  async _load() {
    const headers = this.etag ? { 'If-None-Match': this.etag } : {};
    try {
      const resp = await apiFetch(this.url(), { headers, cache: 'no-store' });
      if (resp.status === 304) return;
      if (!resp.ok) {
        this.note = resp.status === 404 ? `no ${this.name} layer on this map` : `${this.name}: HTTP ${resp.status}`;
        this._empty();
        return;
      }
      const body = await resp.arrayBuffer();
      this.stats.overlayBytes += body.byteLength;
      const npy = parseNpy(body);
      const [h, w] = npy.shape;
      const ox = Number(resp.headers.get('X-Origin-X-M'));
      const oy = Number(resp.headers.get('X-Origin-Y-M'));
      const res = Number(resp.headers.get('X-Resolution-M'));
      const canvas = this.layer.canvas();
      if (h === 0 || w === 0) {
        this._empty();
        return;
      }
      canvas.width = w;
      canvas.height = h;
      const ctx = canvas.getContext('2d');
      const image = ctx.createImageData(w, h);
      paint(this.indices(npy), w, h, this.table, image);
      ctx.putImageData(image, 0, 0);
      this.layer.setBounds(frame.bounds(ox, oy, ox + w * res, oy + h * res));
      this.etag = resp.headers.get('ETag');
      this.note = '';
      this.loads += 1;
    } catch (err) {
      this.note = `${this.name}: ${err.message || err}`;
    }
  }

  _empty() {
    const canvas = this.layer.canvas();
    canvas.width = 1;
    canvas.height = 1;
    this.etag = null;
  }
}

export function costmapIndices(npy) {
  return npy.data; // uint8 Nav2 costs are their own palette index
}

export function probabilityIndices(npy) {
  return quantise(npy.data);
}

/** Wall segments of GET /v1/maps/{id}/lines?format=geojson; a 404 (no such route yet) leaves it empty. */
export class WallsOverlay {
  constructor(map, { mapId, pane, intervalMs, stats }) {
    this.map = map;
    this.mapId = mapId;
    this.stats = stats;
    this.layer = L.geoJSON(null, {
      pane,
      coordsToLatLng: (c) => frame.toLatLng(c[0], c[1]),
      style: () => ({ color: '#d01c1c', weight: 3, opacity: 0.9, className: 'sm-wall' }),
    });
    this.etag = null;
    this.note = '';
    this.segments = 0;
    this.refresher = new Refresher(intervalMs, () => this._load());
    this.layer.on('add', () => this.refresh());
  }

  refresh() {
    if (this.map.hasLayer(this.layer)) this.refresher.request();
  }

  async _load() {
    const headers = this.etag ? { 'If-None-Match': this.etag } : {};
    try {
      const url = `v1/maps/${encodeURIComponent(this.mapId)}/lines?format=geojson`;
      const resp = await apiFetch(url, { headers, cache: 'no-store' });
      if (resp.status === 304) return;
      if (!resp.ok) {
        this.note = resp.status === 404 ? 'no wall lines for this map' : `walls: HTTP ${resp.status}`;
        this.layer.clearLayers();
        this.segments = 0;
        return;
      }
      const text = await resp.text();
      this.stats.overlayBytes += text.length;
      const collection = JSON.parse(text);
      this.layer.clearLayers();
      const lines = (collection.features || []).filter((f) => f.geometry && /LineString$/.test(f.geometry.type));
      this.layer.addData({ type: 'FeatureCollection', features: lines });
      this.segments = lines.length;
      this.etag = resp.headers.get('ETag');
      this.note = '';
    } catch (err) {
      this.note = `walls: ${err.message || err}`;
    }
  }
}
