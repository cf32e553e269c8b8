// The calc language server for VS Code: starts `calc lsp` (the executable
// in the `calc.path` setting) for .cal files. Everything else (diagnostics,
// hover, definition, completion, formatting) is the server's.
"use strict";

const vscode = require("vscode");
const { LanguageClient } = require("vscode-languageclient/node");

let client;

function activate(context) {
  const command = vscode.workspace.getConfiguration("calc").get("path", "calc");
  const server = { command, args: ["lsp"] };
  client = new LanguageClient(
    "calc",
    "calc language server",
    { run: server, debug: server },
    { documentSelector: [{ scheme: "file", language: "cal" }] }
  );
  context.subscriptions.push(client);
  return client.start();
}

function deactivate() {
  return client ? client.stop() : undefined;
}

module.exports = { activate, deactivate };
