// The operator's live map viewer. One stream per page (GET /v1/maps/{id}/events) drives everything: a
// snapshot of the tiles, then tile changes, robot poses and published plans. Page parameters: map=ID, and
// for tests and benchmarks max_events, max_s, pose_interval_s, stale_after_s (passed on to the stream) and
// tile_interval_ms (the most often one changing tile is refetched).
//
// window.sonarmapViewer exposes the pieces (map, frame, layers, stream, stats) to tests and benchmarks.

/* global L */
import { frame, makeCrs } from './frame.js';
import { apiFetch, initKey, onAuthProblem, setKey } from './http.js';
import { CanvasOverlay, RasterOverlay, WallsOverlay, costmapIndices, probabilityIndices } from './overlays.js';
import { costmapLut, dynamicLut } from './palette.js';
import { RobotsLayer } from './robots.js';
import { EventStream } from './stream.js';
import { NpyTileLayer } from './tiles.js';
import { Legend } from './legend.js';
import { Tools } from './tools.js';
import { ViewControl } from './view.js';

const STREAM_PARAMS = ['max_events', 'max_s', 'pose_interval_s', 'stale_after_s'];
const $ = (id) => document.getElementById(id);

async function getJson(url) {
  const resp = await apiFetch(url, { cache: 'no-store' });
  if (!resp.ok) throw new Error(`${url}: HTTP ${resp.status}`);
  return resp.json();
}

async function firstMap(wanted) {
  for (let attempt = 0; ; attempt++) {
    try {
      const { maps } = await getJson('v1/maps');
      if (maps.length) return { maps, summary: maps.find((m) => m.map_id === wanted) || maps[0] };
      $('stream-status').textContent = 'no map yet: waiting for robots';
    } catch (err) {
      $('stream-status').textContent = `server unreachable (${err.message}); retrying`;
    }
    await new Promise((resolve) => setTimeout(resolve, Math.min(1000 * 2 ** attempt, 10000)));
  }
}

function keyForm() {
  const form = $('key-form');
  onAuthProblem((status, write) => {
    form.hidden = false;
    // An open-read server answers reads without a key: a 401 on a write asks for a key for that write only.
    if (status === 401) $('key-status').textContent = write ? 'planning needs an API key (plan scope)' : 'this server needs an API key';
    else $('key-status').textContent = write ? 'the key lacks the plan scope' : 'the key lacks the read scope';
  });
  form.addEventListener('submit', (e) => {
    e.preventDefault();
    setKey($('key').value.trim());
    location.reload();
  });
}

async function boot() {
  initKey();
  keyForm();
  const params = new URLSearchParams(location.search);
  const { maps, summary } = await firstMap(params.get('map'));
  const mapId = summary.map_id;
  const select = $('map-select');
  for (const m of maps) select.add(new Option(m.map_id, m.map_id, false, m.map_id === mapId));
  select.addEventListener('change', () => {
    params.set('map', select.value);
    location.search = params.toString();
  });

  const stats = { startedMs: performance.now(), firstSnapshotMs: null, firstFullMapMs: null, tileRequests: 0,
    tile304: 0, tileUnchanged: 0, tileSkips: 0, tile404: 0, tileErrors: 0, tileBytes: 0, tilePaints: 0, overlayBytes: 0, events: {} };
  const map = L.map('map', { crs: makeCrs(summary.resolution_m), minZoom: -4, maxZoom: 5, zoomSnap: 0.25,
    zoomDelta: 0.5, attributionControl: false });
  for (const [name, z] of [['costmap', 350], ['dynamic', 360], ['walls', 420], ['plans', 440], ['robots', 450]]) {
    map.createPane(name).style.zIndex = String(z);
  }
  map.setView(frame.toLatLng(0, 0), 0, { animate: false });
  const viewState = (s) => {
    $('view-fit').classList.toggle('active', s.autoFit);
    if ($('follow').value !== (s.following || '')) $('follow').value = s.following || '';
  };
  const view = new ViewControl(map, { summaryUrl: `v1/maps/${encodeURIComponent(mapId)}`, fetchJson: getJson,
    onChange: viewState });
  const initial = view.fitSummary(summary);

  const tiles = new NpyTileLayer(mapId, summary.tile_cells, stats, {
    scheme: $('scheme').value, minIntervalMs: Number(params.get('tile_interval_ms') || 1000),
  }).addTo(map);
  const planOptions = () => ({ robot_radius_m: Number($('radius').value) || 0.25, unknown: $('unknown').value });
  const costmap = new RasterOverlay(map, {
    name: 'costmap', pane: 'costmap', intervalMs: 3000, stats, table: costmapLut(), indices: costmapIndices,
    url: () => {
      const o = planOptions();
      return `v1/maps/${encodeURIComponent(mapId)}/costmap?format=npy&mark_unknown=true&robot_radius_m=${o.robot_radius_m}`
        + `&unknown=${o.unknown}`;
    },
  });
  const dynamic = new RasterOverlay(map, {
    name: 'dynamic', pane: 'dynamic', intervalMs: 1000, stats, table: dynamicLut(), indices: probabilityIndices,
    url: () => `v1/maps/${encodeURIComponent(mapId)}/dynamic?format=npy`,
  });
  const walls = new WallsOverlay(map, { mapId, pane: 'walls', intervalMs: 3000, stats });
  const robots = new RobotsLayer(map, { pane: 'robots', confidence: Number($('confidence').value),
    radiusM: Number($('radius').value) || 0.25 });
  const toolStatus = (text) => { $('tool-status').textContent = text; };
  const tools = new Tools(map, { mapId, pane: 'plans', options: planOptions, onStatus: toolStatus });
  walls.layer.addTo(map);
  robots.group.addTo(map);
  robots.trails.addTo(map);
  tools.plans.addTo(map);
  L.control.layers(null, {
    'map tiles': tiles, walls: walls.layer, costmap: costmap.layer, dynamic: dynamic.layer,
    robots: robots.group, trails: robots.trails, plans: tools.plans,
  }, { collapsed: false, position: 'topright' }).addTo(map);
  L.control.scale({ imperial: false, position: 'bottomleft' }).addTo(map);
  const legend = new Legend(map, { walls: walls.layer, costmap: costmap.layer, dynamic: dynamic.layer,
    robots: robots.group, trails: robots.trails, plans: tools.plans }, $('legend'));
  $('view-fit').addEventListener('click', () => view.fitMap());
  $('follow').addEventListener('change', () => view.follow($('follow').value));
  $('clear-plans').addEventListener('click', () => tools.clearPlans());

  $('scheme').addEventListener('change', () => {
    tiles.setScheme($('scheme').value);
    legend.setScheme($('scheme').value);
  });
  $('confidence').addEventListener('change', () => robots.setConfidence(Number($('confidence').value)));
  for (const [id, mode] of [['tool-plan', 'plan'], ['tool-measure', 'measure']]) {
    $(id).addEventListener('click', (e) => {
      e.stopPropagation();
      const now = tools.setMode(mode);
      $('tool-plan').classList.toggle('active', now === 'plan');
      $('tool-measure').classList.toggle('active', now === 'measure');
    });
  }
  for (const id of ['radius', 'unknown']) $(id).addEventListener('change', () => { costmap.etag = null; costmap.refresh(); });
  $('radius').addEventListener('change', () => robots.setRadius(Number($('radius').value)));
  map.on('mousemove', (e) => {
    const p = frame.fromLatLng(e.latlng);
    $('cursor').textContent = `x ${p.x_m.toFixed(2)} m, y ${p.y_m.toFixed(2)} m`;
  });

  let version = summary.version;
  let fitted = initial;
  let resolveReady;
  const ready = new Promise((resolve) => { resolveReady = resolve; });
  tiles.onSettled = () => {
    if (stats.firstFullMapMs === null && stats.firstSnapshotMs !== null && tiles.visible().some((e) => e.known)) {
      stats.firstFullMapMs = performance.now();
    }
  };
  const overlaysChanged = () => {
    costmap.refresh();
    dynamic.refresh();
    walls.refresh();
  };
  const onEvent = (kind, data, id) => {
    stats.events[kind] = (stats.events[kind] || 0) + 1;
    if (kind === 'snapshot' || kind === 'resync') {
      version = data.version;
      if (!fitted && view.autoFit) fitted = view.fitSummary(data.summary);
      tiles.applySnapshot(data.tiles);
      if (stats.firstSnapshotMs === null) stats.firstSnapshotMs = performance.now();
      overlaysChanged();
      resolveReady();
    } else if (kind === 'tiles') {
      version = data.version;
      tiles.applyChanges(data.tiles, data.version);
      overlaysChanged();
      view.mapChanged();
    } else if (kind === 'poses') {
      robots.apply(data);
      for (const r of data.robots) {
        if (![...$('follow').options].some((o) => o.value === r.robot_id)) $('follow').add(new Option(r.robot_id, r.robot_id));
        view.robotMoved(r.robot_id, r.x_m, r.y_m);
      }
    } else if (kind === 'plan') {
      tools.show(data);
    }
    $('stream-status').textContent = `live \u00b7 map ${mapId} v${version} \u00b7 event ${id}`;
  };
  const onState = (s) => {
    const el = $('stream-status');
    el.className = `status ${s.state}`;
    if (s.state === 'reconnecting') el.textContent = `reconnecting in ${(s.delayMs / 1000).toFixed(1)} s${s.error ? ` (${s.error})` : ''}`;
  };
  const query = new URLSearchParams();
  for (const name of STREAM_PARAMS) if (params.has(name)) query.set(name, params.get(name));
  const url = `v1/maps/${encodeURIComponent(mapId)}/events${query.toString() ? `?${query}` : ''}`;
  const stream = new EventStream(url, { onEvent, onState }).start();
  setInterval(() => {
    const notes = [costmap.note, dynamic.note, walls.note].filter(Boolean);
    $('notes').textContent = notes.join('; ');
  }, 1000);

  window.sonarmapViewer = { L, map, frame, mapId, summary, tiles, costmap, dynamic, walls, robots, tools, stream, stats,
    ready, CanvasOverlay, view, legend, version: () => version };
}

boot().catch((err) => {
  $('stream-status').textContent = `viewer failed: ${err.message || err}`;
  console.error(err);
});
