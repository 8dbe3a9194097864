// The page's one server-sent-events stream, read with fetch (not EventSource) so that every reconnect,
// also after an HTTP error, carries Last-Event-ID and waits with exponential backoff and jitter.

import { apiFetch } from './http.js';

/** "V.S" (or "V") -> [V, S]; null for null. */
export function parseId(text) {
  if (text === null || text === undefined) return null;
  const [v, s] = String(text).split('.');
  return [Number(v), Number(s || 0)];
}

/** Sign of a - b for two event ids (null is before everything). */
export function compareIds(a, b) {
  const pa = parseId(a);
  const pb = parseId(b);
  if (pa === null || pb === null) return pa === pb ? 0 : pa === null ? -1 : 1;
  return pa[0] !== pb[0] ? Math.sign(pa[0] - pb[0]) : Math.sign(pa[1] - pb[1]);
}

const LOG_KEPT = 20000;

export class EventStream {
  /**
   * url: the stream; onEvent(kind, data, id); onState({state, delayMs?, error?}).
   * Backoff: the server's retry (1 s) doubled per failed attempt up to maxDelayMs, times 0.5..1 jitter;
   * an attempt that delivered an event resets it.
   */
  constructor(url, { onEvent, onState = () => {}, maxDelayMs = 30000 }) {
    this.url = url;
    this.onEvent = onEvent;
    this.onState = onState;
    this.maxDelayMs = maxDelayMs;
    this.baseDelayMs = 1000;
    this.lastId = null;
    this.attempt = 0;
    this.bytes = 0;
    this.violations = 0; // ids that did not increase (must stay 0)
    this.log = []; // {id, event, conn} of every event received, oldest first (conn: index in connects)
    this.connects = []; // {atMs, lastEventId} of every connection attempt
    this.stopped = false;
    this.controller = null;
  }

  start() {
    this._loop();
    return this;
  }

  stop() {
    this.stopped = true;
    if (this.controller) this.controller.abort();
  }

  /** Drop the connection as a network failure would (the reconnect path then runs). */
  cut() {
    if (this.controller) this.controller.abort();
  }

  async _loop() {
    while (!this.stopped) {
      let got = 0;
      let error = null;
      try {
        got = await this._once();
      } catch (err) {
        error = err;
        got = err.got || 0;
      }
      if (this.stopped) return;
      if (got > 0) this.attempt = 0;
      const delayMs = Math.min(this.maxDelayMs, this.baseDelayMs * 2 ** this.attempt) * (0.5 + 0.5 * Math.random());
      this.attempt += 1;
      this.onState({ state: 'reconnecting', delayMs, error: error ? String(error.message || error) : null });
      await new Promise((resolve) => setTimeout(resolve, delayMs));
    }
  }

  async _once() {
    const headers = { Accept: 'text/event-stream' };
    if (this.lastId !== null) headers['Last-Event-ID'] = this.lastId;
    this.controller = new AbortController();
    this.connects.push({ atMs: performance.now(), lastEventId: this.lastId });
    const resp = await apiFetch(this.url, { headers, cache: 'no-store', signal: this.controller.signal });
    if (!resp.ok) throw new Error(`stream answered HTTP ${resp.status}`);
    this.onState({ state: 'live' });
    const reader = resp.body.getReader();
    const decoder = new TextDecoder();
    let buffer = '';
    let got = 0;
    let event = { id: null, kind: 'message', data: [] };
    try {
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        this.bytes += value.byteLength;
        buffer += decoder.decode(value, { stream: true });
        let start = 0;
        for (let nl = buffer.indexOf('\n', start); nl >= 0; nl = buffer.indexOf('\n', start)) {
          let line = buffer.slice(start, nl);
          start = nl + 1;
          if (line.endsWith('\r')) line = line.slice(0, -1);
          if (line === '') {
            if (event.data.length) {
              this._dispatch(event);
              got += 1;
            }
            event = { id: null, kind: 'message', data: [] };
          } else if (line[0] !== ':') {
            const colon = line.indexOf(':');
            const field = colon < 0 ? line : line.slice(0, colon);
            let val = colon < 0 ? '' : line.slice(colon + 1);
            if (val[0] === ' ') val = val.slice(1);
            if (field === 'id') event.id = val;
            else if (field === 'event') event.kind = val;
            else if (field === 'data') event.data.push(val);
            else if (field === 'retry' && /^\d+$/.test(val)) this.baseDelayMs = Number(val);
          }
        }
        buffer = buffer.slice(start);
      }
    } catch (err) {
      err.got = got;
      throw err;
    }
    return got;
  }

  _dispatch(event) {
    if (event.id !== null) {
      if (compareIds(event.id, this.lastId) <= 0) this.violations += 1;
      this.lastId = event.id;
    }
    this.log.push({ id: event.id, event: event.kind, conn: this.connects.length - 1 });
    if (this.log.length > LOG_KEPT) this.log.splice(0, this.log.length - LOG_KEPT);
    let data;
    try {
      data = JSON.parse(event.data.join('\n'));
    } catch (err) {
      console.warn('sonarmap: an event that is not JSON', err);
      return;
    }
    this.onEvent(event.kind, data, event.id);
  }
}
