"""The browser UI on viser: Verify the N-best queue, Annotate T0, Retrain, Dashboard (see docs/ui.md).

`app.ui.server.UIServer(store, host, port).start()`; `mvboot serve` and `mvboot demo` use it."""
