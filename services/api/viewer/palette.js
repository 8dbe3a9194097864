// Palettes: a cell is quantised once to an index (0..254 for a probability, 255 for never observed), and a
// scheme is a 256-entry lookup table of RGBA pixels, so changing the scheme recolours without a fetch.

export const UNKNOWN = 255;
const STEPS = 254;

function rgba(r, g, b, a = 255) {
  return ((a << 24) | (b << 16) | (g << 8) | r) >>> 0; // little-endian ImageData order
}

function mix(c0, c1, t) {
  return c0.map((v, i) => Math.round(v + (c1[i] - v) * t));
}

function ramp(stops, t) {
  const x = Math.min(Math.max(t, 0), 1) * (stops.length - 1);
  const i = Math.min(Math.floor(x), stops.length - 2);
  return mix(stops[i], stops[i + 1], x - i);
}

/** Probabilities (float32, exactly 0.5 = never observed) -> palette indices. */
export function quantise(prob, out = new Uint8Array(prob.length)) {
  for (let i = 0; i < prob.length; i++) {
    const p = prob[i];
    out[i] = p === 0.5 ? UNKNOWN : Math.round(p * STEPS);
  }
  return out;
}

// The costmap route's colours (services/planning/costmap.py PALETTE): 0 white -> 126 yellow -> 252 red.
function costColour(cost) {
  const t = cost / 252;
  return [255, Math.round(255 * Math.min(Math.max(2 - 2 * t, 0), 1)), Math.round(255 * Math.min(Math.max(1 - 2 * t, 0), 1))];
}

const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
const FREE_THRESH = 0.196;
const OCCUPIED_THRESH = 0.65;

/** Schemes of the map tiles: map (grey as the grid PNG), costmap (cost colours by threshold), raw (viridis). */
export const SCHEMES = {
  map(k) {
    if (k === UNKNOWN) return rgba(205, 205, 205);
    const shade = Math.round(255 * (1 - k / STEPS));
    return rgba(shade, shade, shade);
  },
  costmap(k) {
    if (k === UNKNOWN) return rgba(205, 205, 205);
    const p = k / STEPS;
    if (p >= OCCUPIED_THRESH) return rgba(0, 0, 0);
    if (p <= FREE_THRESH) return rgba(255, 255, 255);
    const [r, g, b] = costColour(252 * (p - FREE_THRESH) / (OCCUPIED_THRESH - FREE_THRESH));
    return rgba(r, g, b);
  },
  raw(k) {
    if (k === UNKNOWN) return rgba(0, 0, 0, 0);
    const [r, g, b] = ramp(VIRIDIS, k / STEPS);
    return rgba(r, g, b);
  },
};

export function lut(scheme) {
  const fn = SCHEMES[scheme] || SCHEMES.map;
  const table = new Uint32Array(256);
  for (let k = 0; k < 256; k++) table[k] = fn(k);
  return table;
}

/** The costmap layer: uint8 Nav2 costs, free transparent, inscribed maroon, lethal black, unknown grey. */
export function costmapLut() {
  const table = new Uint32Array(256);
  table[0] = rgba(0, 0, 0, 0);
  for (let c = 1; c <= 252; c++) {
    const [r, g, b] = costColour(c);
    table[c] = rgba(r, g, b, 170);
  }
  table[253] = rgba(128, 0, 0, 200);
  table[254] = rgba(0, 0, 0, 220);
  table[255] = rgba(205, 205, 205, 110);
  return table;
}

/** The dynamic layer: moving obstacles in magenta, more opaque the more certain; the rest transparent. */
export function dynamicLut() {
  const table = new Uint32Array(256);
  for (let k = 0; k < 256; k++) {
    const p = k / STEPS;
    table[k] = k === UNKNOWN || p <= 0.5 ? rgba(0, 0, 0, 0) : rgba(230, 0, 200, Math.round(60 + 195 * (p - 0.5) * 2));
  }
  return table;
}

/**
 * Paint (h, w) palette indices (row 0 = lowest y) into an ImageData (row 0 = top) through a table.
 */
export function paint(indices, width, height, table, image) {
  const out = new Uint32Array(image.data.buffer);
  for (let r = 0; r < height; r++) {
    const src = (height - 1 - r) * width;
    const dst = r * width;
    for (let c = 0; c < width; c++) out[dst + c] = table[indices[src + c]];
  }
}
