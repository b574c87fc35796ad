// PhenoRig phone page: plain JavaScript, no external assets. State arrives pushed over Server-Sent
// Events (/api/events); commands go to the JSON API with the session cookie set by the pairing page.
(function () {
  "use strict";
  var $ = function (id) { return document.getElementById(id); };
  var ui = {status: null, plans: {}, cameras: {}, camera: null, motionKey: "", alarmKey: null, thumbsTimer: null, runId: null};

  function el(tag, attrs, text) {
    var e = document.createElement(tag);
    Object.keys(attrs || {}).forEach(function (k) {
      if (k === "class") { e.className = attrs[k]; } else { e.setAttribute(k, attrs[k]); }
    });
    if (text !== undefined) { e.textContent = text; }
    return e;
  }

  var toastTimer = null;
  function toast(message, isError) {
    var t = $("toast");
    t.textContent = message;
    t.className = "show" + (isError ? " error" : "");
    clearTimeout(toastTimer);
    toastTimer = setTimeout(function () { t.className = ""; }, isError ? 6000 : 2500);
  }

  function api(method, path, body) {
    var opts = {method: method, credentials: "same-origin", headers: {}};
    if (body !== undefined) {
      opts.headers["Content-Type"] = "application/json";
      opts.body = JSON.stringify(body);
    }
    return fetch(path, opts).then(function (r) {
      return r.json().catch(function () { return {}; }).then(function (data) {
        if (!r.ok) {
          if (r.status === 401) { toast("Not paired: open the pairing link again", true); }
          var err = new Error(data.message || ("HTTP " + r.status));
          err.status = r.status;
          throw err;
        }
        return data;
      });
    });
  }

  function act(method, path, body, okMessage) {
    return api(method, path, body).then(function (data) {
      if (okMessage) { toast(okMessage); }
      return data;
    }).catch(function (err) { toast(err.message, true); throw err; });
  }

  // -- status ----------------------------------------------------------------------------------
  function showRun(run) {
    if (!run) { return; }
    ui.runId = run.run_id;
    var pct = Math.max(0, Math.min(100, run.percent || 0));
    $("run-fill").style.width = pct + "%";
    $("run-progress").textContent = Math.round(pct) + " %";
    $("run-bar").setAttribute("aria-valuenow", String(pct));
    $("run-bar").dataset.state = run.state;
    var line = run.plan + " · " + run.state + " · step " + run.step + "/" + run.steps + " · " +
      run.frames_sent + "/" + run.expected_frames + " frames";
    if (run.remaining_s !== null && run.remaining_s !== undefined && run.state === "running") {
      line += " · " + Math.ceil(run.remaining_s) + " s left";
    }
    if (run.error) { line += " · " + run.error; }
    $("run-line").textContent = line;
    $("run-line").dataset.runId = run.run_id;
    $("run-line").dataset.state = run.state;
  }

  function fmtPose(pose) {
    if (!pose) { return ""; }
    if (pose.turntable_deg !== undefined) { return pose.turntable_deg.toFixed(1) + "°"; }
    if (pose.x_mm !== undefined) {
      return "x " + pose.x_mm.toFixed(1) + " y " + pose.y_mm.toFixed(1) + " z " + pose.z_mm.toFixed(1) + " mm";
    }
    return "";
  }

  function showStatus(st) {
    ui.status = st;
    $("rig").textContent = st.rig;
    var badge = $("state");
    badge.textContent = st.state;
    badge.className = "badge " + st.state;
    showRun(st.run);
    var busy = st.state !== "idle";
    $("start").disabled = busy;
    $("trigger").disabled = busy;
    $("pause").disabled = !st.run || st.run.state !== "running";
    $("resume").disabled = !st.run || (st.run.state !== "paused" && st.run.state !== "pausing");
    $("abort").disabled = !busy || st.state === "aborting";
    var list = $("devices");
    list.textContent = "";
    Object.keys(st.devices).forEach(function (name) {
      var d = st.devices[name];
      var li = el("li", {"data-device": name});
      li.appendChild(el("span", {"class": d.ok ? "ok" : "bad"}, d.ok ? "● " : "✖ "));
      li.appendChild(document.createTextNode(name + " (" + d.role + ") " + fmtPose(d.pose) +
        (d.error ? " — " + d.error : "")));
      list.appendChild(li);
    });
    buildMotion(st.devices);
    showAlarms(st.devices);
    showBoard(st.board);
  }

  // -- the board in the field: heat, throttling, card, clock -----------------------------------
  function showBoard(b) {
    var list = $("board"), warn = $("board-warnings");
    list.textContent = "";
    warn.textContent = "";
    if (!b) { list.appendChild(el("li", {"class": "muted"}, "no board readings yet")); return; }
    (b.warnings || []).forEach(function (w) { warn.appendChild(el("div", {"class": "bad"}, "⚠ " + w)); });
    var rows = [
      ["CPU", b.cpu_temp_c == null ? "—" : b.cpu_temp_c.toFixed(1) + " °C" +
        (b.cpu_freq_ratio == null ? "" : ", " + Math.round(b.cpu_freq_ratio * 100) + " % clock")],
      ["Throttling", b.throttling ? (b.throttling.now.join(", ") || "none") +
        (b.throttling.since_boot.length ? " (since boot: " + b.throttling.since_boot.join(", ") + ")" : "") : "—"],
      ["Card", b.storage_free_mb == null ? "—" : (b.storage_free_mb / 1000).toFixed(1) + " GB free" +
        (b.storage_write_mb_s == null ? "" : ", writing " + b.storage_write_mb_s.toFixed(1) + " MB/s")],
      ["Clock", b.clock_synchronised == null ? "unknown" : b.clock_synchronised ? "synchronised" : "NOT synchronised"],
      ["USB devices", String(b.usb_devices)]
    ];
    rows.forEach(function (r) {
      list.appendChild(el("li", {"data-board": r[0]}, r[0] + ": " + r[1]));
    });
  }

  // -- alarms: what happened, what it means, the buttons that clear it -------------------------
  var CLEAR_LABELS = {unlock: "Unlock", home: "Home", recover: "Recover"};

  function showAlarms(devices) {
    var names = Object.keys(devices).filter(function (n) {
      var d = devices[n];
      return (d.alarm !== null && d.alarm !== undefined) || (d.clear_with && d.clear_with.length);
    });
    var key = JSON.stringify(names.map(function (n) {
      return [n, devices[n].alarm, devices[n].clear_with, devices[n].error];
    }));
    if (key === ui.alarmKey) { return; }
    ui.alarmKey = key;
    var box = $("alarms");
    box.textContent = "";
    $("alarm-card").hidden = !names.length;
    names.forEach(function (name) {
      var d = devices[name];
      var div = el("div", {"class": "alarm-dev", "data-device": name, "data-alarm": String(d.alarm)});
      var title = d.alarm !== null && d.alarm !== undefined ? name + ": ALARM " + d.alarm : name + ": fault";
      div.appendChild(el("div", {"class": "alarm-title"}, title));
      var meaning = d.alarm_text || d.error || "";
      if (meaning) { div.appendChild(el("div", {"class": "small alarm-text"}, meaning)); }
      var row = el("div", {"class": "row buttons"});
      (d.clear_with || []).forEach(function (cmd) {
        var btn = el("button", {type: "button", id: "clear-" + name + "-" + cmd,
                                "class": cmd === "recover" ? "primary" : ""}, CLEAR_LABELS[cmd] || cmd);
        btn.addEventListener("click", function () {
          Array.prototype.forEach.call(row.children, function (b) { b.disabled = true; });
          var path = "/api/devices/" + encodeURIComponent(name) + "/commands/" + encodeURIComponent(cmd);
          act("POST", path, undefined, name + ": " + (CLEAR_LABELS[cmd] || cmd).toLowerCase() + " done")
            .catch(function () {})
            .then(function () {
              Array.prototype.forEach.call(row.children, function (b) { b.disabled = false; });
              ui.alarmKey = null;  // redraw from the next status
            });
        });
        row.appendChild(btn);
      });
      div.appendChild(row);
      box.appendChild(div);
    });
  }

  // -- motion ----------------------------------------------------------------------------------
  function buildMotion(devices) {
    var names = Object.keys(devices).filter(function (n) {
      return devices[n].role === "turntable" || devices[n].role === "stage";
    });
    names.forEach(function (n) {
      var pos = $("pos-" + n);
      if (pos) { pos.textContent = fmtPose(devices[n].pose); }
    });
    var key = names.join(",");
    if (key === ui.motionKey) { return; }
    ui.motionKey = key;
    var box = $("motion");
    box.textContent = "";
    if (!names.length) { box.appendChild(el("p", {"class": "muted"}, "no motion devices on this rig")); }
    names.forEach(function (name) {
      var d = devices[name];
      var div = el("div", {"class": "motion-dev", "data-device": name});
      var head = el("div", {"class": "row"});
      head.appendChild(el("strong", {}, name));
      head.appendChild(el("span", {"class": "muted", id: "pos-" + name}, fmtPose(d.pose)));
      div.appendChild(head);
      var move = function (body) {
        return act("POST", "/api/devices/" + encodeURIComponent(name) + "/move", body, name + " moved");
      };
      if (d.role === "turntable") {
        var angle = el("input", {type: "number", min: "-3600", max: "3600", step: "0.1", id: "angle-" + name,
                                 placeholder: "angle °", inputmode: "decimal"});
        div.appendChild(angle);
        var row = el("div", {"class": "jog"});
        [["−15°", -15], ["Rotate", null], ["+15°", 15]].forEach(function (b) {
          var btn = el("button", {type: "button"}, b[0]);
          btn.addEventListener("click", function () {
            if (b[1] === null) {
              if (angle.value === "") { toast("enter an angle", true); return; }
              move({angle_deg: Number(angle.value)});
            } else { move({angle_deg: b[1], relative: true}); }
          });
          row.appendChild(btn);
        });
        div.appendChild(row);
      } else {
        var step = el("select", {id: "step-" + name});
        [1, 10, 50, 100].forEach(function (s) { step.appendChild(el("option", {value: String(s)}, s + " mm")); });
        step.value = "10";
        div.appendChild(step);
        var grid = el("div", {"class": "jog"});
        ["x", "y", "z"].forEach(function (axis) {
          [-1, 1].forEach(function (sign) {
            var btn = el("button", {type: "button"}, axis.toUpperCase() + (sign < 0 ? " −" : " +"));
            btn.addEventListener("click", function () {
              var body = {relative: true};
              body[axis] = sign * Number(step.value);
              move(body);
            });
            grid.appendChild(btn);
          });
        });
        div.appendChild(grid);
      }
      var home = el("button", {type: "button", "class": "wide"}, "Home " + name);
      home.addEventListener("click", function () {
        act("POST", "/api/devices/" + encodeURIComponent(name) + "/home", undefined, name + " homed");
      });
      div.appendChild(home);
      box.appendChild(div);
    });
  }

  // -- cameras and preview ---------------------------------------------------------------------
  function selectCamera(name) {
    ui.camera = name;
    Array.prototype.forEach.call($("camera-tabs").children, function (b) {
      b.setAttribute("aria-selected", b.dataset.camera === name ? "true" : "false");
    });
    startPreview();
    fillSettings(ui.cameras[name] || {});
    api("GET", "/api/cameras/" + encodeURIComponent(name) + "/settings").then(function (s) {
      ui.cameras[name] = s;
      fillSettings(s);
    }).catch(function () {});
  }

  function startPreview() {
    var img = $("preview");
    if (!ui.camera || document.hidden) { img.removeAttribute("src"); return; }
    img.src = "/api/cameras/" + encodeURIComponent(ui.camera) + "/preview.mjpg?t=" + Date.now();
  }

  function fillSettings(s) {
    $("exposure").value = s.exposure_us !== undefined ? s.exposure_us : "";
    $("gain").value = s.gain !== undefined ? s.gain : "";
    $("wb").value = s.white_balance_k !== undefined ? s.white_balance_k : "";
    $("auto-exposure").checked = !!s.auto_exposure;
    $("auto-wb").checked = !!s.auto_white_balance;
    $("preset").value = "";
  }

  function showFrame(meta) {
    if (meta.source === "run") { scheduleThumbs(); }  // idle previews are not kept as thumbnails
    if (meta.camera !== ui.camera) { return; }
    var parts = [meta.source === "run" ? "run frame " + (meta.step + 1) + "/" + meta.steps : "preview frame"];
    if (meta.exposure_us !== null && meta.exposure_us !== undefined) { parts.push(meta.exposure_us + " µs"); }
    if (meta.gain !== null && meta.gain !== undefined) { parts.push("gain " + meta.gain); }
    if (meta.white_balance_k) { parts.push(meta.white_balance_k + " K"); }
    if (meta.width) { parts.push(meta.width + "×" + meta.height); }
    if (meta.pose && meta.pose.turntable_deg !== undefined) { parts.push(meta.pose.turntable_deg.toFixed(1) + "°"); }
    var box = $("frame-meta");
    box.textContent = parts.join(" · ");
    box.dataset.exposure = String(meta.exposure_us);
    box.dataset.gain = String(meta.gain);
    box.dataset.source = meta.source || "";
    box.dataset.sequence = String(meta.sequence);
  }

  function scheduleThumbs() {
    if (ui.thumbsTimer) { return; }
    ui.thumbsTimer = setTimeout(function () {
      ui.thumbsTimer = null;
      api("GET", "/api/frames").then(showThumbs).catch(function () {});
    }, 1500);
  }

  function showThumbs(data) {
    var box = $("thumbs");
    box.textContent = "";
    data.thumbnails.forEach(function (t) {
      box.appendChild(el("img", {src: t.url, alt: t.camera + " frame", title: t.camera}));
    });
  }

  $("settings-form").addEventListener("submit", function (ev) {
    ev.preventDefault();
    if (!ui.camera) { return; }
    var body = {auto_exposure: $("auto-exposure").checked, auto_white_balance: $("auto-wb").checked};
    [["exposure", "exposure_us"], ["gain", "gain"], ["wb", "white_balance_k"]].forEach(function (f) {
      var v = $(f[0]).value;
      if (v !== "") { body[f[1]] = Number(v); }
    });
    if ($("preset").value) { body.preset = $("preset").value; }
    act("PUT", "/api/cameras/" + encodeURIComponent(ui.camera) + "/settings", body, "settings applied")
      .then(function (s) {
        ui.cameras[ui.camera] = s;
        fillSettings(s);
        $("settings-result").textContent = "applied: " + Object.keys(s).map(function (k) {
          return k + " " + s[k];
        }).join(", ");
      }).catch(function (err) { $("settings-result").textContent = err.message; });
  });

  $("trigger").addEventListener("click", function () {
    act("POST", "/api/trigger", ui.camera ? {cameras: [ui.camera]} : {}, "captured").then(scheduleThumbs);
  });

  // -- plans and runs --------------------------------------------------------------------------
  var SKIP_PARAMS = {kind: 1, description: 1, cameras: 1, strobe: 1, turntable: 1, gantry: 1, targets: 1};

  function showPlan() {
    var name = $("plan").value;
    var spec = ui.plans[name];
    var box = $("plan-params");
    box.textContent = "";
    $("plan-desc").textContent = spec ? (spec.kind + (spec.description ? " — " + spec.description : "")) : "";
    if (!spec) { return; }
    Object.keys(spec).forEach(function (key) {
      var v = spec[key];
      if (SKIP_PARAMS[key] || (v !== null && typeof v === "object")) { return; }
      var input;
      if (typeof v === "boolean") {
        input = el("input", {type: "checkbox", "data-param": key, "data-type": "bool"});
        input.checked = v;
        var lab = el("label", {"class": "check"});
        lab.appendChild(input);
        lab.appendChild(document.createTextNode(" " + key));
        box.appendChild(lab);
        return;
      }
      input = el("input", {type: typeof v === "number" || v === null ? "number" : "text", step: "any",
                           "data-param": key, "data-type": typeof v === "string" ? "str" : "num",
                           id: "param-" + key});
      input.value = v === null ? "" : String(v);
      var label = el("label", {}, key + " ");
      label.appendChild(input);
      box.appendChild(label);
    });
  }

  $("plan").addEventListener("change", showPlan);

  $("start").addEventListener("click", function () {
    var name = $("plan").value;
    var spec = ui.plans[name];
    if (!spec) { return; }
    var params = {};
    Array.prototype.forEach.call(document.querySelectorAll("[data-param]"), function (input) {
      var key = input.dataset.param;
      var value = input.dataset.type === "bool" ? input.checked
        : input.dataset.type === "num" ? (input.value === "" ? null : Number(input.value)) : input.value;
      if (value !== spec[key]) { params[key] = value; }
    });
    act("POST", "/api/runs", {plan: name, params: params}, "run started").then(showRun);
  });

  $("pause").addEventListener("click", function () { act("POST", "/api/run/pause", undefined, "pausing"); });
  $("resume").addEventListener("click", function () { act("POST", "/api/run/resume", undefined, "resumed"); });
  $("abort").addEventListener("click", function () {
    act("POST", "/api/run/abort", {reason: "aborted from the phone page"}, "aborted");
  });

  // -- event log -------------------------------------------------------------------------------
  function logEvent(ev) {
    if (ev.type === "step") { return; }  // steps move the progress bar; the log keeps transitions
    var t = new Date(ev.time_ns / 1e6).toLocaleTimeString();
    if (ev.type === "device_command") { logDeviceCommand(t, ev); return; }
    if (ev.type === "board") { logBoardEvent(t, ev); return; }
    var text = t + " " + (ev.plan || "") + " " + (ev.from ? ev.from + " → " + ev.to : ev.type);
    if (ev.reason) { text += " (" + ev.reason + ")"; }
    if (ev.error) { text += " — " + ev.error; }
    var log = $("log");
    var li = el("li", {"data-to": ev.to || ""}, text);
    log.insertBefore(li, log.firstChild);
    while (log.children.length > 100) { log.removeChild(log.lastChild); }
  }

  function logBoardEvent(t, ev) {
    var what = ev.kind === "clock" ? "clock " + (ev.synchronised ? "synchronised" : "NOT synchronised")
      : ev.kind.replace("_", " ") + " " + ev.bus_path + " " + (ev.device || "");
    var li = el("li", {"data-board-event": ev.kind}, t + " board: " + what);
    var log = $("log");
    log.insertBefore(li, log.firstChild);
    while (log.children.length > 100) { log.removeChild(log.lastChild); }
  }

  function logDeviceCommand(t, ev) {
    var text = t + " " + ev.device + " " + ev.command + " by " + ev.by;
    if (ev.cleared_alarm) { text += " — cleared ALARM " + ev.alarm_before; }
    if (!ev.ok) { text += " — failed: " + ev.error; }
    var li = el("li", {"data-command": ev.command, "data-device": ev.device,
                       "data-cleared": ev.cleared_alarm ? "1" : "0"}, text);
    var log = $("log");
    log.insertBefore(li, log.firstChild);
    while (log.children.length > 100) { log.removeChild(log.lastChild); }
  }

  // -- pushed updates --------------------------------------------------------------------------
  function connect() {
    var source = new EventSource("/api/events");
    source.onopen = function () { $("link").className = "dot"; };
    source.onerror = function () { $("link").className = "dot off"; };  // EventSource reconnects by itself
    source.addEventListener("status", function (m) { showStatus(JSON.parse(m.data)); });
    source.addEventListener("frame", function (m) { showFrame(JSON.parse(m.data)); });
    source.addEventListener("event", function (m) {
      var ev = JSON.parse(m.data);
      if (ev.progress) { showRun(ev.progress); }
      logEvent(ev);
    });
  }

  document.addEventListener("visibilitychange", startPreview);  // no stream while the screen is off

  Promise.all([api("GET", "/api/status"), api("GET", "/api/plans"), api("GET", "/api/cameras"),
               api("GET", "/api/events/recent?limit=30"), api("GET", "/api/frames")])
    .then(function (r) {
      showStatus(r[0]);
      ui.plans = r[1];
      var select = $("plan");
      Object.keys(ui.plans).sort().forEach(function (n) { select.appendChild(el("option", {value: n}, n)); });
      showPlan();
      ui.cameras = r[2];
      var tabs = $("camera-tabs");
      Object.keys(ui.cameras).forEach(function (name) {
        var b = el("button", {type: "button", "class": "tab", role: "tab", "data-camera": name}, name);
        b.addEventListener("click", function () { selectCamera(name); });
        tabs.appendChild(b);
      });
      r[3].forEach(logEvent);
      showThumbs(r[4]);
      var first = Object.keys(ui.cameras)[0];
      if (first) { selectCamera(first); }
      connect();
      document.body.dataset.ready = "1";
    })
    .catch(function (err) { toast("cannot load the rig: " + err.message, true); });
})();
