// Where the view looks: fitted to the map, refitted as the map grows until the operator pans or zooms
// (then it stays where they put it until "fit map" is pressed again), or following one robot.
//
// The map's extent comes from its summary (GET /v1/maps/{id}), read again at most every REFIT_MS while
// tiles keep changing, and only while auto-fit is on.

import { frame } from './frame.js';

const REFIT_MS = 2000;

export class ViewControl {
  constructor(map, { summaryUrl, fetchJson, onChange = () => {} }) {
    this.map = map;
    this.summaryUrl = summaryUrl;
    this.fetchJson = fetchJson;
    this.onChange = onChange;
    this.autoFit = true;
    this.following = null; // robot id
    this.fits = 0; // fits done (tests)
    this.bounds = null; // [x0, y0, x1, y1] of the last fit
    this.programmatic = 0;
    this.lastCheckMs = -Infinity;
    this.checking = false;
    // A move the viewer did not make is the operator's: stop fitting and following.
    const userMoved = () => {
      if (this.programmatic > 0) return;
      if (this.autoFit || this.following) {
        this.autoFit = false;
        this.following = null;
        this.onChange(this.state());
      }
    };
    map.on('dragstart', userMoved);
    map.on('zoomstart', userMoved);
  }

  state() {
    return { autoFit: this.autoFit, following: this.following, fits: this.fits, bounds: this.bounds };
  }

  _moving(fn) {
    this.programmatic += 1;
    try {
      fn();
    } finally {
      this.programmatic -= 1;
    }
  }

  /** Fit the view to a map summary's bounds (nothing for an empty map). */
  fitSummary(summary) {
    const b = summary && summary.bounds;
    if (!b || !(b.x_max_m > b.x_min_m && b.y_max_m > b.y_min_m)) return false;
    const box = [b.x_min_m, b.y_min_m, b.x_max_m, b.y_max_m];
    this._moving(() => this.map.fitBounds(frame.bounds(...box), { animate: false, padding: [12, 12] }));
    this.bounds = box;
    this.fits += 1;
    return true;
  }

  /** "fit map": fit now and keep refitting as the map grows. */
  async fitMap() {
    this.autoFit = true;
    this.following = null;
    this.lastCheckMs = -Infinity;
    await this.mapChanged(true);
    this.onChange(this.state());
  }

  /** Tiles changed: with auto-fit on, refit if the map grew past the last fitted bounds. */
  async mapChanged(force = false) {
    if (!this.autoFit || this.checking) return;
    const now = performance.now();
    if (!force && now - this.lastCheckMs < REFIT_MS) return;
    this.lastCheckMs = now;
    this.checking = true;
    try {
      const summary = await this.fetchJson(this.summaryUrl);
      const b = summary.bounds;
      const grown = !this.bounds || b.x_min_m < this.bounds[0] || b.y_min_m < this.bounds[1]
        || b.x_max_m > this.bounds[2] || b.y_max_m > this.bounds[3];
      if (this.autoFit && (force || grown)) this.fitSummary(summary);
    } catch (err) {
      console.warn('sonarmap: map summary', err);
    } finally {
      this.checking = false;
    }
  }

  /** Follow a robot (null: stop); its poses then keep it in the middle of the view. */
  follow(robotId) {
    this.following = robotId || null;
    if (this.following) this.autoFit = false;
    this.onChange(this.state());
  }

  /** A robot moved: recentre on it if it is the one followed. */
  robotMoved(robotId, x_m, y_m) {
    if (robotId !== this.following) return;
    this._moving(() => this.map.panTo(frame.toLatLng(x_m, y_m), { animate: false }));
  }
}
