// Click to plan (start, then goal: POST /v1/maps/{id}/plans, which plans as POST .../plan and publishes the
// path to every viewer of the map) and a measure tool (click points, double-click or Esc to finish).
//
// The goal takes an orientation as RViz's "2D Goal Pose" does: press on the goal, drag toward the heading
// wanted, release (a plain click: no orientation). The map does not pan while a goal is dragged.

/* global L */
import { apiFetch } from './http.js';
import { frame } from './frame.js';

const PLANS_SHOWN = 8;
const DRAG_MIN_PX = 6; // a shorter drag is a click: no orientation
const ARROW_M = 0.8;

/** [x, y] points of an arrow from (x, y) along yaw: the shaft, then the head. */
export function arrowPoints(x, y, yaw, lengthM = ARROW_M) {
  const tip = [x + lengthM * Math.cos(yaw), y + lengthM * Math.sin(yaw)];
  const back = 0.3 * lengthM;
  const left = [tip[0] - back * Math.cos(yaw - 0.45), tip[1] - back * Math.sin(yaw - 0.45)];
  const right = [tip[0] - back * Math.cos(yaw + 0.45), tip[1] - back * Math.sin(yaw + 0.45)];
  return [[x, y], tip, left, tip, right];
}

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
    this.cleared = new Set(); // plan ids the operator cleared (a plan event does not bring them back)
    this.pressed = null; // {latlng, point} of a goal being dragged
    this.ignoreClick = false;
    this.dragArrow = L.polyline([], { pane, className: 'sm-goal-drag', color: '#b71c1c', weight: 3 });
    map.on('click', (e) => this._click(e));
    map.on('mousedown', (e) => this._press(e));
    map.on('mousemove', (e) => this._drag(e));
    map.on('mouseup', (e) => this._release(e));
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
    // While picking points a press-and-drag orients the goal instead of panning the map.
    if (this.mode === 'plan') this.map.dragging.disable();
    else this.map.dragging.enable();
    if (this.mode === 'none') this.map.doubleClickZoom.enable();
    else this.map.doubleClickZoom.disable();
    this.onStatus(this.mode === 'plan' ? 'plan: click the start' : this.mode === 'measure' ? 'measure: click points, double-click to end' : '');
    return this.mode;
  }

  _press(e) {
    this.ignoreClick = false;
    if (this.mode !== 'plan' || !this.start) return;
    this.pressed = { latlng: e.latlng, point: e.containerPoint };
    this.dragArrow.setLatLngs([]).addTo(this.plans);
  }

  _yawOf(e) {
    const dx = e.containerPoint.x - this.pressed.point.x;
    const dy = e.containerPoint.y - this.pressed.point.y;
    if (Math.hypot(dx, dy) < DRAG_MIN_PX) return null;
    const a = frame.fromLatLng(this.pressed.latlng);
    const b = frame.fromLatLng(e.latlng);
    return Math.atan2(b.y_m - a.y_m, b.x_m - a.x_m);
  }

  _drag(e) {
    if (!this.pressed) return;
    const yaw = this._yawOf(e);
    const g = frame.fromLatLng(this.pressed.latlng);
    this.dragArrow.setLatLngs(yaw === null ? [] : arrowPoints(g.x_m, g.y_m, yaw).map(([x, y]) => frame.toLatLng(x, y)));
    if (yaw !== null) this.onStatus(`plan: goal heading ${(yaw * 180 / Math.PI).toFixed(0)} deg (release to plan)`);
  }

  _release(e) {
    if (!this.pressed) return;
    const yaw = this._yawOf(e);
    const goal = frame.fromLatLng(this.pressed.latlng);
    this.pressed = null;
    this.plans.removeLayer(this.dragArrow);
    this.ignoreClick = true; // the click that follows this mouseup
    const start = this.start;
    this._clearStart();
    this.plan(start, goal, yaw);
  }

  /** Remove every plan drawn (they stay cleared when their events come again). */
  clearPlans() {
    for (const [id, shown] of this.shown) {
      for (const layer of shown.layers) this.plans.removeLayer(layer);
      this.cleared.add(id);
    }
    this.shown.clear();
    this._clearStart();
    this.onStatus('plans cleared');
  }

  _click(e) {
    const p = frame.fromLatLng(e.latlng);
    if (this.mode === 'plan') {
      if (this.ignoreClick) {
        this.ignoreClick = false;
        return;
      }
      if (!this.start) {
        this.start = p;
        this.startMarker = L.circleMarker(e.latlng, { pane: this.pane, radius: 6, color: '#1b5e20', fillColor: '#66bb6a',
          fillOpacity: 1, className: 'sm-plan-start' }).addTo(this.plans);
        this.onStatus('plan: click the goal (drag from it to set its heading)');
      }
    } else if (this.mode === 'measure') {
      const last = this.measurePoints[this.measurePoints.length - 1];
      // A double-click's two clicks land where the last point is: no zero-length segments.
      if (last && this.map.latLngToContainerPoint(frame.toLatLng(last.x_m, last.y_m)).distanceTo(e.containerPoint) < 3) return;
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

  async plan(start, goal, goalYawRad = null) {
    const body = { start: { x_m: start.x_m, y_m: start.y_m }, goal: { x_m: goal.x_m, y_m: goal.y_m }, ...this.options() };
    if (goalYawRad !== null && goalYawRad !== undefined) body.goal_yaw_rad = goalYawRad;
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
    if (this.shown.has(published.plan_id) || this.cleared.has(published.plan_id)) return;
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
    if (published.goal_yaw_rad !== null && published.goal_yaw_rad !== undefined) {
      const [gx, gy] = published.goal;
      layers.push(L.polyline(arrowPoints(gx, gy, published.goal_yaw_rad).map(([x, y]) => frame.toLatLng(x, y)),
        { pane: this.pane, className: 'sm-plan-heading', color: '#b71c1c', weight: 3 }));
    }
    for (const layer of layers) layer.addTo(this.plans);
    this.shown.set(published.plan_id, { layers, plan: published });
    while (this.shown.size > PLANS_SHOWN) {
      const [oldest] = this.shown.keys();
      for (const layer of this.shown.get(oldest).layers) this.plans.removeLayer(layer);
      this.shown.delete(oldest);
    }
  }
}
