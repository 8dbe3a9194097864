// GET /docs: Swagger UI (vendored, pinned: vendor/swagger-ui, swagger-ui-dist 5.36.0) over this server's
// OpenAPI document. A file, not an inline script, so the page keeps the viewer's Content-Security-Policy; no
// request leaves the server (validatorUrl null: no badge from the online validator).

/* global SwaggerUIBundle */
window.ui = SwaggerUIBundle({
  url: 'openapi.json',
  dom_id: '#swagger-ui',
  layout: 'BaseLayout',
  deepLinking: true,
  showExtensions: true,
  showCommonExtensions: true,
  validatorUrl: null,
  presets: [SwaggerUIBundle.presets.apis],
});
