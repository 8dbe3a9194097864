// The legend: what each colour of the tile scheme and of every layer shown means, redrawn when the scheme
// changes or a layer is switched on or off. It lives in the side panel, where it never covers the map.

/* global L */

const TILE_LEGENDS = {
  map: [['#000000', 'occupied (p = 1)'], ['#808080', 'p = 0.5'], ['#ffffff', 'free (p = 0)'],
    ['#cdcdcd', 'unknown (never seen)']],
  costmap: [['#000000', 'occupied (p \u2265 0.65)'], ['#ffff00', 'uncertain, yellow to red as p rises'],
    ['#ffffff', 'free (p \u2264 0.196)'], ['#cdcdcd', 'unknown']],
  raw: [['#fde725', 'p = 1'], ['#21918c', 'p = 0.5'], ['#440154', 'p = 0'], ['transparent', 'unknown (not drawn)']],
};
const LAYER_LEGENDS = {
  walls: [['#d01c1c', 'wall line (Hough)', 'line']],
  costmap: [['#ffff00', 'inflation cost (yellow to red near obstacles)'], ['#800000', 'inscribed (robot radius)'],
    ['#000000', 'lethal'], ['#cdcdcd', 'unknown (not costed in colour)']],
  dynamic: [['#e600c8', 'moving or new obstacle (recent)']],
  robots: [['#42a5f5', 'robot (footprint disc)'], ['#f48fb1', 'position ellipse (dashed: drawn enlarged)'],
    ['#ef6c00', 'heading uncertainty']],
  trails: [['#2e7d32', 'trail', 'line']],
  plans: [['#00838f', 'plan', 'line'], ['#66bb6a', 'start'], ['#ef5350', 'goal (arrow: orientation)']],
};

export class Legend {
  /** layers: name -> Leaflet layer (LAYER_LEGENDS keys); el: the panel's element the legend is drawn in. */
  constructor(map, layers, el) {
    this.map = map;
    this.layers = layers;
    this.el = el;
    this.scheme = 'map';
    map.on('layeradd layerremove', () => this.render());
    this.render();
  }

  setScheme(scheme) {
    this.scheme = scheme;
    this.render();
  }

  /** The sections drawn now: [{title, entries: [[colour, label, kind]]}] (tests read it). */
  sections() {
    const out = [{ title: `map tiles (${this.scheme})`, entries: TILE_LEGENDS[this.scheme] || TILE_LEGENDS.map }];
    for (const [name, layer] of Object.entries(this.layers)) {
      if (this.map.hasLayer(layer)) out.push({ title: name, entries: LAYER_LEGENDS[name] });
    }
    return out;
  }

  render() {
    this.el.replaceChildren();
    for (const section of this.sections()) {
      const head = L.DomUtil.create('div', 'sm-legend-title', this.el);
      head.textContent = section.title;
      for (const [colour, label, kind] of section.entries) {
        const row = L.DomUtil.create('div', 'sm-legend-row', this.el);
        const swatch = L.DomUtil.create('span', `sm-swatch${kind === 'line' ? ' sm-swatch-line' : ''}`, row);
        swatch.style.background = colour;
        const text = L.DomUtil.create('span', 'sm-legend-label', row);
        text.textContent = label;
      }
    }
  }
}
