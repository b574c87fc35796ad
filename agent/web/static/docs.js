// A self-contained reference of the agent's HTTP API, rendered from its OpenAPI schema (no CDN).
(function () {
  "use strict";
  var main = document.getElementById("docs");
  function add(parent, tag, text, cls) {
    var e = document.createElement(tag);
    if (text !== undefined) { e.textContent = text; }
    if (cls) { e.className = cls; }
    parent.appendChild(e);
    return e;
  }
  function ref(schema, spec) {
    if (schema && schema.$ref) { return spec.components.schemas[schema.$ref.split("/").pop()]; }
    return schema;
  }
  function describe(schema, spec) {
    schema = ref(schema, spec) || {};
    var alts = schema.anyOf || schema.oneOf;
    if (alts) { return alts.map(function (s) { return describe(s, spec); }).join(" | "); }
    var t = schema.type || (schema.enum ? "enum" : "any");
    var limits = [];
    ["minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum", "minLength", "maxLength", "pattern"]
      .forEach(function (k) { if (schema[k] !== undefined) { limits.push(k + " " + schema[k]); } });
    if (schema.enum) { limits.push("one of " + schema.enum.join(", ")); }
    return t + (limits.length ? " (" + limits.join(", ") + ")" : "");
  }
  fetch("/api/openapi.json", {credentials: "same-origin"}).then(function (r) { return r.json(); })
    .then(function (spec) {
      var intro = add(main, "section", undefined, "card");
      add(intro, "h2", spec.info.title + " " + spec.info.version);
      add(intro, "p", spec.info.description);
      Object.keys(spec.paths).forEach(function (path) {
        Object.keys(spec.paths[path]).forEach(function (method) {
          var op = spec.paths[path][method];
          var card = add(main, "section", undefined, "card");
          add(card, "h2", method.toUpperCase() + " " + path);
          if (op.summary) { add(card, "p", op.summary, "muted"); }
          var params = (op.parameters || []).map(function (p) {
            return p.in + " " + p.name + ": " + describe(p.schema, spec);
          });
          var body = op.requestBody && op.requestBody.content["application/json"];
          if (body) {
            var schema = ref(body.schema, spec);
            if (schema && schema.anyOf) { schema = ref(schema.anyOf[0], spec); }
            Object.keys((schema && schema.properties) || {}).forEach(function (k) {
              params.push("body " + k + ": " + describe(schema.properties[k], spec));
            });
          }
          if (params.length) {
            var ul = add(card, "ul", undefined, "list");
            params.forEach(function (p) { add(ul, "li", p); });
          }
        });
      });
    });
})();
