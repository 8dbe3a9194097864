// Map tiles drawn on canvas from the .npy bytes of GET /v1/maps/{id}/tiles/{tx}/{ty}, through a palette.
//
// Leaflet owns one <div> per tile on screen; inside it, one <canvas> that this layer keeps for as long as
// the tile is on screen. A changed tile is refetched with If-None-Match and, once its new bytes have fully
// arrived, painted into the same canvas in one putImageData: the DOM node stays, nothing flickers and
// the rest of the map is not touched.

/* global L */
import { frame } from './frame.js';
import { parseNpy } from './npy.js';
import { apiFetch } from './http.js';
import { lut, paint, quantise } from './palette.js';

const CACHED_TILES = 1024; // decoded tiles kept off screen (64 KiB each)
const RETRY_MS = 3000;

export const NpyTileLayer = L.GridLayer.extend({
  options: {
    minNativeZoom: 0,
    maxNativeZoom: 0,
    minZoom: -20, // GridLayer hides itself below its minZoom (default 0): show the tiles, scaled, at every zoom
    maxZoom: 20,
    noWrap: true,
    updateWhenZooming: false,
    keepBuffer: 1,
    className: 'sm-tiles',
    scheme: 'map',
    minIntervalMs: 1000, // the most often one tile is refetched while it keeps changing
  },

  initialize(mapId, tileCells, stats, options) {
    L.setOptions(this, { ...options, tileSize: tileCells });
    this.mapId = mapId;
    this.cells = tileCells;
    this.stats = stats;
    this.entries = new Map(); // "tx,ty" -> entry
    this.table = lut(this.options.scheme);
    this.onSettled = null; // called when every tile on screen that has data is drawn and current
    this.on('tileunload', (e) => this._unload(e.tile));
  },

  _entry(tx, ty) {
    const key = `${tx},${ty}`;
    let entry = this.entries.get(key);
    if (!entry) {
      entry = { key, tx, ty, el: null, canvas: null, ctx: null, image: null, data: null, etag: null,
        version: null, wanted: null, known: false, dirty: false, inflight: false, again: false, timer: null,
        lastFetchMs: -Infinity, paints: 0, usedMs: 0 };
      this.entries.set(key, entry);
    }
    return entry;
  },

  createTile(coords, done) {
    const el = L.DomUtil.create('div', 'sm-tile');
    const { tx, ty } = frame.serverTile(coords);
    el.dataset.tx = tx;
    el.dataset.ty = ty;
    const entry = this._entry(tx, ty);
    entry.el = el;
    entry.usedMs = performance.now();
    if (entry.data) this._paint(entry);
    // A fetch in flight paints into whichever element the tile has when it lands.
    if (entry.known && !entry.inflight && (entry.dirty || !entry.data)) this._fetch(entry);
    Promise.resolve().then(() => done(null, el)); // Leaflet wants it after createTile has returned
    return el;
  },

  _unload(el) {
    const entry = this.entries.get(`${el.dataset.tx},${el.dataset.ty}`);
    if (entry && entry.el === el) {
      entry.el = null;
      entry.canvas = null;
      entry.ctx = null;
      entry.image = null;
    }
    this._evict();
  },

  _evict() {
    const cached = [...this.entries.values()].filter((e) => e.data && !e.el);
    if (cached.length <= CACHED_TILES) return;
    cached.sort((a, b) => a.usedMs - b.usedMs);
    for (const e of cached.slice(0, cached.length - CACHED_TILES)) {
      e.data = null;
      e.etag = null;
    }
  },

  /** A snapshot or resync: the tiles with data and their versions; tiles not listed hold nothing. */
  applySnapshot(tiles) {
    const listed = new Set();
    for (const t of tiles) {
      const entry = this._entry(t.tx, t.ty);
      listed.add(entry.key);
      entry.known = true;
      if (entry.version !== t.version || !entry.data) entry.dirty = true;
      entry.wanted = Math.max(entry.wanted ?? t.version, t.version);
    }
    for (const entry of this.entries.values()) {
      if (!listed.has(entry.key) && entry.known) {
        entry.known = false;
        entry.data = null;
        entry.etag = null;
        entry.version = null;
        entry.wanted = null;
        this._clear(entry);
      }
    }
    for (const entry of this.entries.values()) if (entry.el && entry.dirty) this._fetch(entry);
    this._checkSettled();
  },

  /**
   * A tiles event of map version `version`: these tiles changed at it; the ones on screen are refetched,
   * unless the tile we hold is that version already (fetched after the change: refetching it is no news).
   */
  applyChanges(tiles, version) {
    for (const t of tiles) {
      const entry = this._entry(t.tx, t.ty);
      entry.known = true;
      if (entry.data && entry.version !== null && version !== undefined && entry.version >= version) {
        this.stats.tileSkips += 1;
        continue;
      }
      entry.dirty = true;
      // The newest version announced: a fetch in flight that answers with it (it left after the change)
      // needs no second fetch.
      if (version !== undefined) entry.wanted = Math.max(entry.wanted ?? version, version);
      if (entry.el) this._fetch(entry);
    }
  },

  setScheme(scheme) {
    this.options.scheme = scheme;
    this.table = lut(scheme);
    for (const entry of this.entries.values()) if (entry.el && entry.data) this._paint(entry);
  },

  /** Entries on screen (for tests and the status line). */
  visible() {
    return [...this.entries.values()].filter((e) => e.el);
  },

  _url(entry) {
    return `v1/maps/${encodeURIComponent(this.mapId)}/tiles/${entry.tx}/${entry.ty}?format=npy`;
  },

  async _fetch(entry) {
    if (entry.inflight) {
      entry.again = true;
      return;
    }
    const waitMs = entry.lastFetchMs + this.options.minIntervalMs - performance.now();
    if (waitMs > 0) {
      if (entry.timer === null) {
        entry.timer = setTimeout(() => {
          entry.timer = null;
          if (entry.el && entry.dirty) this._fetch(entry);
        }, waitMs);
      }
      return;
    }
    entry.inflight = true;
    entry.dirty = false;
    entry.lastFetchMs = performance.now();
    const headers = entry.etag && entry.data ? { 'If-None-Match': entry.etag } : {};
    try {
      const resp = await apiFetch(this._url(entry), { headers, cache: 'no-store' });
      this.stats.tileRequests += 1;
      if (resp.status === 304) {
        this.stats.tile304 += 1;
        this.stats.tileUnchanged += 1;
      } else if (resp.status === 404) {
        this.stats.tile404 += 1;
        entry.data = null;
        entry.etag = null;
        this._clear(entry);
      } else if (resp.ok) {
        const body = await resp.arrayBuffer();
        this.stats.tileBytes += body.byteLength;
        const npy = parseNpy(body);
        if (npy.shape[0] !== this.cells || npy.shape[1] !== this.cells) throw new Error(`tile shape ${npy.shape}`);
        const had = entry.data ? entry.version : null;
        entry.data = quantise(npy.data, entry.data || undefined);
        entry.etag = resp.headers.get('ETag');
        entry.version = Number(resp.headers.get('X-Tile-Version'));
        if (had !== null && had === entry.version) this.stats.tileUnchanged += 1; // fetched for nothing
        this._paint(entry);
      } else {
        throw new Error(`tile answered HTTP ${resp.status}`);
      }
    } catch (err) {
      this.stats.tileErrors += 1;
      console.warn('sonarmap: tile', entry.key, err);
      entry.inflight = false;
      entry.again = false;
      entry.dirty = true;
      if (entry.timer === null) { // again later, not in a tight loop against a failing server
        entry.timer = setTimeout(() => {
          entry.timer = null;
          if (entry.el && entry.dirty) this._fetch(entry);
        }, RETRY_MS);
      }
      return;
    }
    entry.inflight = false;
    if ((entry.again || entry.dirty) && entry.data && entry.wanted !== null && entry.version >= entry.wanted) {
      // Changes announced while it was in flight, and the answer already holds them.
      this.stats.tileSkips += 1;
      entry.again = false;
      entry.dirty = false;
    }
    if (entry.el && (entry.again || entry.dirty)) {
      entry.again = false;
      entry.dirty = true;
      this._fetch(entry);
    } else {
      entry.again = false;
    }
    this._checkSettled();
  },

  _paint(entry) {
    if (!entry.el) return;
    if (!entry.canvas) {
      const canvas = document.createElement('canvas');
      canvas.width = this.cells;
      canvas.height = this.cells;
      canvas.className = 'sm-tile-canvas';
      entry.el.appendChild(canvas);
      entry.canvas = canvas;
      entry.ctx = canvas.getContext('2d');
      entry.image = entry.ctx.createImageData(this.cells, this.cells);
    }
    paint(entry.data, this.cells, this.cells, this.table, entry.image);
    entry.ctx.putImageData(entry.image, 0, 0);
    entry.paints += 1;
    this.stats.tilePaints += 1;
  },

  _clear(entry) {
    if (entry.canvas) {
      entry.canvas.remove();
      entry.canvas = null;
      entry.ctx = null;
      entry.image = null;
    }
  },

  /** True when every tile on screen that has data is drawn and has no newer version pending. */
  settled() {
    return this.visible().every((e) => !e.known || (e.data && !e.dirty && !e.inflight));
  },

  _checkSettled() {
    if (this.onSettled && this.settled()) this.onSettled();
  },
});
