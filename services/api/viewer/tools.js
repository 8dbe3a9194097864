// Click to plan (start, then goal: POST /v1/maps/{id}/plans, which plans as POST .../plan and publishes the
// path to every viewer of the map) and a measure tool (click points, double-click or Esc to finish).

/* global L */
import { apiFetch } from './http.js';
import { frame } from './frame.js';

const PLANS_SHOWN = 8;

function fmtM(m) {
  return `${m.toFixed(m < 10 ? 2 : 1)} m`;
}

function problemText(resp, body) {
  if (body && typeof body === 'object' && (body.detail || body.title)) return `${resp.status}: ${body.detail || body.title}`;
  return `HTTP ${resp.status}`;
}

export class Tools {
  constructor(map, { mapId, pane, options, onStatus }) {
    this.map = map;
    this.mapId = mapId;
    this.options = options; // () => {robot_radius_m, unknown}
    this.onStatus = onStatus;
    this.mode = 'none';
    this.plans = L.layerGroup();
    this.measureLayer = L.layerGroup();
    this.pane = pane;
    this.start = null;
    this.startMarker = null;
    this.shown = new Map(); // plan_id -> {layers, plan}
    this.requests = []; // bodies of the plan requests sent (for tests)
    this.measurePoints = [];
    this.measureLine = L.polyline([], { pane, className: 'sm-measure', color: '#6a1b9a', weight: 2, dashArray: '6 4' });
    this.measureLine.addTo(this.measureLayer);
    this.measureM = 0;
    map.on('click', (e) => this._click(e));
    map.on('dblclick', () => this._finishMeasure());
    document.addEventListener('keydown', (e) => {
      if (e.key === 'Escape') this.setMode('none');
    });
  }

  setMode(mode) {
    if (this.mode === 'measure' && mode !== 'measure') this._finishMeasure();
    this.mode = this.mode === mode ? 'none' : mode;
    if (this.mode !== 'plan') this._clearStart();
    if (this.mode === 'measure') {
      this.measurePoints = [];
      this.measureLine.setLatLngs([]);
      this.measureM = 0;
      this.measureLayer.addTo(this.map);
    }
    this.map.getContainer().classList.toggle('sm-picking', this.mode !== 'none');
    if (this.mode === 'none') this.map.doubleClickZoom.enable();
    else this.map.doubleClickZoom.disable();
    this.onStatus(this.mode === 'plan' ? 'plan: click the start' : this.mode === 'measure' ? 'measure: click points, double-click to end' : '');
    return this.mode;
  }

  _click(e) {
    const p = frame.fromLatLng(e.latlng);
    if (this.mode === 'plan') {
      if (!this.start) {
        this.start = p;
        this.startMarker = L.circleMarker(e.latlng, { pane: this.pane, radius: 6, color: '#1b5e20', fillColor: '#66bb6a',
          fillOpacity: 1, className: 'sm-plan-start' }).addTo(this.plans);
        this.onStatus('plan: click the goal');
      } else {
        const start = this.start;
        this._clearStart();
        this.plan(start, p);
      }
    } else if (this.mode === 'measure') {
      const last = this.measurePoints[this.measurePoints.length - 1];
      if (last) this.measureM += Math.hypot(p.x_m - last.x_m, p.y_m - last.y_m);
      this.measurePoints.push(p);
      this.measureLine.setLatLngs(this.measurePoints.map((q) => frame.toLatLng(q.x_m, q.y_m)));
      this.onStatus(`measure: ${fmtM(this.measureM)} over ${Math.max(this.measurePoints.length - 1, 0)} segments`);
    }
  }

  _finishMeasure() {
    if (this.mode !== 'measure') return;
    if (this.measurePoints.length > 1) {
      this.measureLine.bindTooltip(fmtM(this.measureM), { permanent: true, className: 'sm-measure-label' }).openTooltip();
    }
  }

  _clearStart() {
    if (this.startMarker) this.plans.removeLayer(this.startMarker);
    this.startMarker = null;
    this.start = null;
  }

  async plan(start, goal) {
    const body = { start: { x_m: start.x_m, y_m: start.y_m }, goal: { x_m: goal.x_m, y_m: goal.y_m }, ...this.options() };
    this.requests.push(body);
    this.onStatus('planning\u2026');
    try {
      const resp = await apiFetch(`v1/maps/${encodeURIComponent(this.mapId)}/plans`, {
        method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(body), cache: 'no-store',
      });
      const answer = await resp.json().catch(() => null);
      if (!resp.ok) {
        this.onStatus(`no plan: ${problemText(resp, answer)}`);
        return null;
      }
      this.show(answer);
      this.onStatus(`plan: ${fmtM(answer.plan.length_m)}`);
      return answer;
    } catch (err) {
      this.onStatus(`no plan: ${err.message || err}`);
      return null;
    }
  }

  /** Draw a published plan (from our own request or a plan event), once per plan_id. */
  show(published) {
    if (this.shown.has(published.plan_id)) return;
    const path = published.plan.path_m.map(([x, y]) => frame.toLatLng(x, y));
    const line = L.polyline(path, { pane: this.pane, className: 'sm-plan', color: '#00838f', weight: 4, opacity: 0.9 });
    const end = path[path.length - 1] || frame.toLatLng(published.goal[0], published.goal[1]);
    const goal = L.circleMarker(end, { pane: this.pane, radius: 6, color: '#b71c1c', fillColor: '#ef5350', fillOpacity: 1,
      className: 'sm-plan-goal' });
    goal.bindTooltip(`${published.label ? `${published.label}: ` : ''}${fmtM(published.plan.length_m)}`,
      { permanent: true, direction: 'right', className: 'sm-plan-label', offset: [8, 0] });
    const start = L.circleMarker(frame.toLatLng(published.start[0], published.start[1]), { pane: this.pane, radius: 5,
      color: '#1b5e20', fillColor: '#66bb6a', fillOpacity: 1, className: 'sm-plan-start' });
    const layers = [line, start, goal];
    for (const layer of layers) layer.addTo(this.plans);
    this.shown.set(published.plan_id, { layers, plan: published });
    while (this.shown.size > PLANS_SHOWN) {
      const [oldest] = this.shown.keys();
      for (const layer of this.shown.get(oldest).layers) this.plans.removeLayer(layer);
      this.shown.delete(oldest);
    }
  }
}
