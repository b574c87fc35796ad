// The pairing link carries the token in the URL fragment (never sent to the server by the browser);
// post it once to get the session cookie, then replace this page so the token leaves the history.
(function () {
  "use strict";
  var status = document.getElementById("pair-status");
  var match = /(?:^|[#&])token=([^&]+)/.exec(location.hash);
  if (!match) {
    status.textContent = "This link has no token: scan the QR code shown on the agent's console again.";
    return;
  }
  fetch("/api/pair", {
    method: "POST", credentials: "same-origin",
    headers: {"Content-Type": "application/json"},
    body: JSON.stringify({token: decodeURIComponent(match[1])})
  }).then(function (r) {
    return r.json().then(function (body) {
      if (!r.ok) { throw new Error(body.message || ("HTTP " + r.status)); }
      status.textContent = "Paired with rig " + body.rig + ".";
      location.replace("/");
    });
  }).catch(function (err) {
    status.textContent = "Pairing failed: " + err.message;
  });
})();
