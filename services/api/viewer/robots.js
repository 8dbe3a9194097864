// Robots: position and heading, the 2 x 2 position covariance as an ellipse at a stated confidence, the
// yaw uncertainty as a wedge, the trail, and a stale mark once a robot has stopped reporting.
//
// The ellipse is drawn above the body disc (a localised robot's 2 cm ellipse would hide under its disc),
// and an ellipse smaller on screen than MIN_ELLIPSE_PX is drawn scaled up to it, dashed, with the factor in
// the robot's label. The disc is the robot's footprint: its config's footprint_radius_m, else the radius the
// panel plans with.

/* global L */
import { frame } from './frame.js';

const TRAIL_POINTS = 2000;
const TRAIL_STEP_M = 0.02;
const BODY_RADIUS_M = 0.2;
const MIN_ELLIPSE_PX = 8; // semi-major axis on screen below which the ellipse is drawn enlarged
const HEADING_M = 0.5;
const WEDGE_M = 0.8;
// Two-sided standard normal quantiles: the yaw wedge spans yaw +- z sigma_yaw at the same confidence.
const NORMAL_Z = { 0.5: 0.6745, 0.68: 0.9945, 0.9: 1.6449, 0.95: 1.96, 0.99: 2.5758 };

/** Mahalanobis radius of a 2-D Gaussian's confidence region: sqrt of the chi-square(2) quantile. */
export function chi2Radius2d(confidence) {
  return Math.sqrt(-2 * Math.log(1 - confidence));
}

/**
 * The confidence ellipse of the (x, y) block of a row-major 3x3 covariance, from the eigen decomposition
 * of the symmetric 2x2 [[a, b], [b, d]]: eigenvalues m +- r, major axis at 0.5 atan2(2b, a - d).
 */
export function covarianceEllipse(cov9, confidence) {
  const a = cov9[0];
  const b = 0.5 * (cov9[1] + cov9[3]);
  const d = cov9[4];
  const m = 0.5 * (a + d);
  const r = Math.hypot(0.5 * (a - d), b);
  const major = Math.max(m + r, 0);
  const minor = Math.max(m - r, 0);
  const angle = 0.5 * Math.atan2(2 * b, a - d);
  const k = chi2Radius2d(confidence);
  return {
    confidence,
    eigenvalues: [major, minor],
    major_axis: [Math.cos(angle), Math.sin(angle)],
    minor_axis: [-Math.sin(angle), Math.cos(angle)],
    semi_major_m: k * Math.sqrt(major),
    semi_minor_m: k * Math.sqrt(minor),
    angle_rad: angle,
  };
}

/** n points [x_m, y_m] of an ellipse around (x, y). */
export function ellipsePoints(x, y, e, n = 72) {
  const c = Math.cos(e.angle_rad);
  const s = Math.sin(e.angle_rad);
  const out = [];
  for (let i = 0; i < n; i++) {
    const t = (2 * Math.PI * i) / n;
    const u = e.semi_major_m * Math.cos(t);
    const v = e.semi_minor_m * Math.sin(t);
    out.push([x + c * u - s * v, y + s * u + c * v]);
  }
  return out;
}

/** The yaw wedge: (x, y), then an arc of radius WEDGE_M over yaw +- z sigma_yaw (half-angle at most pi). */
export function yawWedge(x, y, yaw, varYaw, confidence, n = 24) {
  const z = NORMAL_Z[confidence] ?? 1.6449;
  const half = Math.min(z * Math.sqrt(Math.max(varYaw, 0)), Math.PI);
  const out = [[x, y]];
  for (let i = 0; i <= n; i++) {
    const t = yaw - half + (2 * half * i) / n;
    out.push([x + WEDGE_M * Math.cos(t), y + WEDGE_M * Math.sin(t)]);
  }
  return { half_angle_rad: half, points: out };
}

const ll = (pts) => pts.map(([x, y]) => frame.toLatLng(x, y));

export class RobotsLayer {
  constructor(map, { pane, confidence = 0.9, radiusM = BODY_RADIUS_M }) {
    this.map = map;
    this.confidence = confidence;
    this.radiusM = radiusM;
    this.group = L.layerGroup([], { pane }); // bodies, headings, ellipses, wedges
    this.trails = L.layerGroup([], { pane });
    this.pane = pane;
    this.robots = new Map(); // robot_id -> drawn robot
    map.on('zoomend', () => { for (const robot of this.robots.values()) this._draw(robot); });
  }

  /** The body disc's radius: the robot's footprint (metres). */
  setRadius(radiusM) {
    if (!(radiusM > 0)) return;
    this.radiusM = radiusM;
    for (const robot of this.robots.values()) this._draw(robot);
  }

  /** A poses event: robots whose pose or stale state changed, and robots that left the map. */
  apply(event) {
    for (const r of event.robots) this._update(r);
    for (const id of event.removed || []) this._remove(id);
  }

  setConfidence(confidence) {
    this.confidence = confidence;
    for (const robot of this.robots.values()) this._draw(robot);
  }

  _remove(id) {
    const robot = this.robots.get(id);
    if (!robot) return;
    for (const layer of robot.layers) this.group.removeLayer(layer);
    this.trails.removeLayer(robot.trail);
    this.robots.delete(id);
  }

  _update(state) {
    let robot = this.robots.get(state.robot_id);
    if (!robot) {
      const opts = { pane: this.pane, interactive: false };
      robot = {
        id: state.robot_id,
        state,
        trailPoints: [],
        ellipse: null,
        wedge: null,
        ellipseLayer: L.polygon([], { ...opts, smoothFactor: 0, className: 'sm-ellipse', color: '#d81b60', weight: 2,
          fillColor: '#f48fb1', fillOpacity: 0.35 }),
        wedgeLayer: L.polygon([], { ...opts, smoothFactor: 0, className: 'sm-wedge', color: '#ef6c00', weight: 1, fillOpacity: 0.25 }),
        body: L.circle(frame.toLatLng(state.x_m, state.y_m), { ...opts, radius: this._bodyRadius(state), className: 'sm-robot',
          color: '#0d47a1', weight: 2, fillColor: '#42a5f5', fillOpacity: 0.6 }),
        heading: L.polyline([], { ...opts, className: 'sm-heading', color: '#0d47a1', weight: 3 }),
        trail: L.polyline([], { ...opts, className: 'sm-trail', color: '#2e7d32', weight: 2, opacity: 0.7 }),
      };
      // Drawn in this order: the ellipse last, above the disc.
      robot.layers = [robot.wedgeLayer, robot.body, robot.heading, robot.ellipseLayer];
      for (const layer of robot.layers) this.group.addLayer(layer);
      this.trails.addLayer(robot.trail);
      robot.body.bindTooltip('', { permanent: true, direction: 'right', className: 'sm-robot-label', offset: [8, 0] });
      this.robots.set(state.robot_id, robot);
    }
    robot.state = state;
    const last = robot.trailPoints[robot.trailPoints.length - 1];
    if (!last || Math.hypot(state.x_m - last[0], state.y_m - last[1]) >= TRAIL_STEP_M) {
      robot.trailPoints.push([state.x_m, state.y_m]);
      if (robot.trailPoints.length > TRAIL_POINTS) robot.trailPoints.shift();
      robot.trail.setLatLngs(ll(robot.trailPoints));
    }
    this._draw(robot);
  }

  /** The disc: the footprint the robot's config gives, else the radius the panel plans with. */
  _bodyRadius(state) {
    return state.footprint_radius_m > 0 ? state.footprint_radius_m : this.radiusM;
  }

  _draw(robot) {
    const s = robot.state;
    const cov = s.pose_covariance;
    robot.body.setLatLng(frame.toLatLng(s.x_m, s.y_m));
    robot.body.setRadius(this._bodyRadius(s));
    robot.heading.setLatLngs(ll([[s.x_m, s.y_m],
      [s.x_m + HEADING_M * Math.cos(s.yaw_rad), s.y_m + HEADING_M * Math.sin(s.yaw_rad)]]));
    if (cov && cov.length === 9) {
      robot.ellipse = covarianceEllipse(cov, this.confidence);
      // Too small to see at this zoom: drawn enlarged (dashed), the factor in the label.
      const pxPerM = this.map.project(frame.toLatLng(1, 0)).x - this.map.project(frame.toLatLng(0, 0)).x;
      const majorPx = robot.ellipse.semi_major_m * pxPerM;
      robot.ellipseScale = majorPx > 0 && majorPx < MIN_ELLIPSE_PX ? MIN_ELLIPSE_PX / majorPx : 1;
      const drawn = { ...robot.ellipse, semi_major_m: robot.ellipse.semi_major_m * robot.ellipseScale,
        semi_minor_m: robot.ellipse.semi_minor_m * robot.ellipseScale };
      robot.ellipsePoints = ellipsePoints(s.x_m, s.y_m, drawn);
      robot.ellipseLayer.setLatLngs(ll(robot.ellipsePoints));
      robot.ellipseLayer.setStyle({ dashArray: robot.ellipseScale > 1 ? '4 3' : null });
      robot.wedge = yawWedge(s.x_m, s.y_m, s.yaw_rad, cov[8], this.confidence);
      robot.wedgeLayer.setLatLngs(ll(robot.wedge.points));
    } else {
      robot.ellipse = null;
      robot.ellipseScale = 1;
      robot.wedge = null;
      robot.ellipseLayer.setLatLngs([]);
      robot.wedgeLayer.setLatLngs([]);
    }
    const stale = Boolean(s.stale);
    robot.stale = stale;
    const colour = stale ? '#757575' : '#0d47a1';
    robot.body.setStyle({ color: colour, fillColor: stale ? '#bdbdbd' : '#42a5f5', dashArray: stale ? '3 3' : null });
    robot.heading.setStyle({ color: colour });
    const el = robot.body.getElement();
    if (el) el.classList.toggle('sm-stale', stale);
    const seen = s.last_seen_unix_s ? new Date(s.last_seen_unix_s * 1000).toLocaleTimeString() : 'never';
    let label = robot.id;
    if (robot.ellipse) {
      const size = robot.ellipse.semi_major_m;
      const text = size < 1 ? `${(100 * size).toFixed(1)} cm` : `${size.toFixed(2)} m`;
      label += ` \u00b7 ${Math.round(100 * this.confidence)}% ${text}`;
      if (robot.ellipseScale > 1) label += ` (ellipse drawn \u00d7${robot.ellipseScale.toFixed(robot.ellipseScale < 10 ? 1 : 0)})`;
    }
    robot.body.setTooltipContent(stale ? `${label} \u00b7 stale (last seen ${seen})` : label);
    const tip = robot.body.getTooltip();
    if (tip && tip.getElement()) tip.getElement().classList.toggle('sm-stale-label', stale);
  }

  /** What is drawn, for tests: id -> {x_m, y_m, yaw_rad, stale, ellipse, ellipse_points, wedge}. */
  describe() {
    const out = {};
    for (const [id, r] of this.robots) {
      out[id] = { x_m: r.state.x_m, y_m: r.state.y_m, yaw_rad: r.state.yaw_rad, stale: r.stale,
        ellipse: r.ellipse, ellipse_points: r.ellipsePoints || null, ellipse_scale: r.ellipseScale ?? 1,
        body_radius_m: r.body.getRadius(), wedge: r.wedge, trail_points: r.trailPoints.length };
    }
    return out;
  }
}
