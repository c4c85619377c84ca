"""The browser script that spaces scene-click releases so viser's throttled click sender drops none, and keeps a key
pressed meanwhile behind the click before it."""

# viser's browser client sends at most one scene click per 20 ms and keeps only the latest (WebsocketUtils.ts); when
# the page is busy, releases are handled before that throttle's timer has run and all but the last are lost. This
# script (run once per page) replays every release on the canvas from a timer GAP ms after the one before, so the
# throttle's timer (due earlier) always runs between two releases; other pointer events wait behind a held release.
# A key pressed while a release is held, or within GAP ms of one, waits too and is replayed after it: otherwise its
# hotkey command (sent at once) reaches the server before the click and acts on the joint the click was for.
POINTER_SPACER_JS = """
(() => {
  if (window.mvbPointerSpacer) return;
  window.mvbPointerSpacer = true;
  const GAP = 40, queue = [];
  let lastUp = -1e9, timer = null;
  const copy = (e) => {
    const ev = new PointerEvent(e.type, {bubbles: true, cancelable: true, composed: true, clientX: e.clientX,
      clientY: e.clientY, screenX: e.screenX, screenY: e.screenY, button: e.button, buttons: e.buttons,
      pointerId: e.pointerId, pointerType: e.pointerType, isPrimary: e.isPrimary, ctrlKey: e.ctrlKey,
      shiftKey: e.shiftKey, altKey: e.altKey, metaKey: e.metaKey, width: e.width, height: e.height,
      pressure: e.pressure});
    ev.mvbReplay = true;
    return ev;
  };
  const copyKey = (e) => {
    const ev = new KeyboardEvent(e.type, {bubbles: true, cancelable: true, composed: true, key: e.key, code: e.code,
      location: e.location, repeat: e.repeat, ctrlKey: e.ctrlKey, shiftKey: e.shiftKey, altKey: e.altKey,
      metaKey: e.metaKey});
    ev.mvbReplay = true;
    return ev;
  };
  const pump = () => {
    timer = null;
    while (queue.length) {
      const [target, ev] = queue[0];
      if (ev.type === "pointerup") {
        const wait = lastUp + GAP - performance.now();
        if (wait > 0 || !ev.mvbTimed) { ev.mvbTimed = true; timer = setTimeout(pump, Math.max(wait, 0)); return; }
        lastUp = performance.now();
      } else if (ev instanceof KeyboardEvent) {  // after the click before it has left the throttled sender
        const wait = lastUp + GAP - performance.now();
        if (wait > 0) { timer = setTimeout(pump, wait); return; }
      }
      queue.shift();
      target.dispatchEvent(ev);
    }
  };
  const holdKey = (e) => {
    if (e.mvbReplay || e.target instanceof HTMLInputElement || e.target instanceof HTMLTextAreaElement) return;
    if (!queue.length && performance.now() >= lastUp + GAP) return;
    e.stopImmediatePropagation();
    e.preventDefault();
    queue.push([e.target, copyKey(e)]);
    if (timer === null) pump();
  };
  for (const t of ["keydown", "keyup"]) window.addEventListener(t, holdKey, true);
  const hold = (e) => {
    if (e.mvbReplay || !(e.target instanceof HTMLCanvasElement)) return;
    if (!queue.length && e.type !== "pointerup") return;
    e.stopImmediatePropagation();
    queue.push([e.target, copy(e)]);
    if (timer === null) pump();
  };
  for (const t of ["pointerdown", "pointermove", "pointerup", "pointercancel"]) window.addEventListener(t, hold, true);
})();
"""

