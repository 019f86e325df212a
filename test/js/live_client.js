// The official Foxglove WebSocket client (@foxglove/ws-protocol's FoxgloveClient over `ws`), as a
// viewer script would use it: connect (retrying until the server is up), subscribe to every
// advertised channel, keep every message, status and the close event; write them as JSON.
//
//   node live_client.js URL OUT.json [--subprotocols a,b] [--connect-timeout S]
//
// Default subprotocol: foxglove.sdk.v1 (what foxglove-sdk servers accept). The client's own
// default (FoxgloveClient.SUPPORTED_SUBPROTOCOL, foxglove.websocket.v1) gets HTTP 400 from them:
// recorded as `rejected` {status, body}. Run by test/test_live_view.py.
"use strict";
const fs = require("fs");
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, out, ...rest] = process.argv.slice(2);
const opt = (name, dflt) => {
  const i = rest.indexOf(name);
  return i >= 0 ? rest[i + 1] : dflt;
};
const subprotocols = opt("--subprotocols", "foxglove.sdk.v1").split(",");
const deadline = Date.now() + 1000 * Number(opt("--connect-timeout", "60"));

const result = {
  defaultSubprotocol: FoxgloveClient.SUPPORTED_SUBPROTOCOL,
  offered: subprotocols, subprotocol: null, serverInfo: null, channels: {},
  messages: [], statuses: [], close: null, rejected: null, errors: [],
};
const topicOfSub = new Map();

function finish() {
  fs.writeFileSync(out, JSON.stringify(result));
  process.exit(0);
}

function connect() {
  const ws = new WebSocket(url, subprotocols);
  let opened = false;
  ws.on("unexpected-response", (_req, res) => {   // the handshake refused: record it, stop
    let body = "";
    res.on("data", (d) => { body += d; });
    res.on("end", () => {
      result.rejected = { status: res.statusCode, body };
      finish();
    });
  });
  const client = new FoxgloveClient({ ws });
  client.on("open", () => {
    opened = true;
    result.subprotocol = ws.protocol;
  });
  client.on("serverInfo", (info) => { result.serverInfo = info; });
  client.on("advertise", (channels) => {
    for (const ch of channels) {
      result.channels[ch.id] = ch;
      topicOfSub.set(client.subscribe(ch.id), ch.topic);
    }
  });
  client.on("message", ({ subscriptionId, timestamp, data }) => {
    const bytes = Buffer.from(data.buffer, data.byteOffset, data.byteLength);
    result.messages.push([topicOfSub.get(subscriptionId), timestamp.toString(),
      bytes.toString("base64")]);
  });
  client.on("status", (s) => { result.statuses.push({ ...s, afterMessages: result.messages.length }); });
  client.on("error", (e) => { if (opened) result.errors.push(String(e)); });
  client.on("close", (e) => {
    if (!opened) {                  // not up yet: try again until the deadline
      if (result.rejected === null && Date.now() < deadline) {
        setTimeout(connect, 200);
      } else if (result.rejected === null) {
        result.errors.push(`no connection to ${url} before the deadline`);
        finish();
      }
      return;
    }
    result.close = { code: e.code, reason: String(e.reason), wasClean: e.wasClean };
    finish();
  });
}

connect();
process.on("SIGTERM", () => {           // the test gave up waiting: keep what arrived
  result.errors.push("SIGTERM before the server closed the connection");
  finish();
});
