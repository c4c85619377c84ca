"""The viser server: one App (shared state) and, per browser, its own GUI and scene (Verify, Annotate, Dashboard,
Retrain). Hotkeys are per-client commands (gui.add_command): Y accept, N reject, K skip, U undo, 1–5 finger
rejects, R raw detections, V enlarge the next view, Z enlarge the worst view, J / Shift+J the next / previous joint
to correct (then a click on the enlarged view places it); in Annotate O (next click occluded), X (joint absent; on
a multiview frame: hidden in this view), U (undo click), V / Shift+V (the frame's next / previous view). W A S D Q E
and the arrows are left to viser's camera."""

from __future__ import annotations

import secrets
import sys
import threading
import traceback

import viser

from app.loop.validate import validation_summary
from app.ui.access import (
    NAME_RE,
    Access,
    access_for,
    browser_host,
    is_loopback,
    reviewer_of,
    start_viser,
    url_with_token,
)
from app.ui.annotate import AnnotateView
from app.ui.dashboard import dashboard_html
from app.ui.retrain import JobState, markdown_text, pck_of
from app.ui.state import App
from app.ui.verify import READ_ONLY_NOTE, VerifyView
from db.store import RoundStatus

STORAGE_KEY = "mvboot_reviewer"
LOGIN_KEY = "mvboot_reviewer_name"
MODES = ("Verify", "Annotate", "Dashboard")


def browser_reviewer_id(client: viser.ClientHandle) -> str:
    """A browser's own reviewer id, kept in its localStorage (created on first visit), so a reload resumes: for a
    server without a token (loopback), where nobody is named."""
    try:
        rid = client.local_storage.get_item(STORAGE_KEY, timeout=5.0)
    except Exception:
        rid = None
    if not rid or len(rid) > 64 or not all(c.isalnum() or c in "-_." for c in rid):
        rid = "reviewer-" + secrets.token_hex(3)
        try:
            client.local_storage.set_item(STORAGE_KEY, rid)
        except Exception:
            pass
    return rid


def stored_login(client: viser.ClientHandle) -> str | None:
    """The reviewer name this browser gave at the login (localStorage), if it is still a valid name."""
    try:
        name = client.local_storage.get_item(LOGIN_KEY, timeout=5.0)
    except Exception:
        return None
    return name if isinstance(name, str) and NAME_RE.fullmatch(name) else None


class LoginForm:
    """A shared token names nobody: the browser is asked who is reviewing, once (kept in its localStorage), and the
    name goes with the verdicts. Nothing of the review is built until a valid name is given."""

    def __init__(self, client: viser.ClientHandle, on_name):
        self.client, self.on_name = client, on_name
        self._done = threading.Lock()  # a double click opens one review GUI
        gui = client.gui
        self.folder = gui.add_folder("Who is reviewing?")
        with self.folder:
            self.note = gui.add_markdown("Your name goes with your verdicts and labels (letters, digits, `._@-`).")
            self.field = gui.add_text("Your name", "")
            self.button = gui.add_button("Start reviewing")
        self.button.on_click(lambda _: self.submit())

    def submit(self) -> None:
        name = self.field.value.strip()
        if not NAME_RE.fullmatch(name):
            self.note.content = "A name is 1–64 letters, digits or `._@-`, starting with a letter or digit."
            return
        if not self._done.acquire(blocking=False):
            return
        try:
            self.client.local_storage.set_item(LOGIN_KEY, name)
        except Exception:  # noqa: BLE001 - the name still holds for this page
            traceback.print_exc()
        self.folder.remove()
        self.on_name(name)


class ClientUI:
    def __init__(self, app: App, client: viser.ClientHandle, reviewer: str | None = None):
        self.app = app
        self.client = client
        self.reviewer = reviewer or browser_reviewer_id(client)
        gui = client.gui
        self.mode = "Verify"
        self.mode_buttons = gui.add_button_group("Mode", list(MODES))
        self.mode_buttons.on_click(lambda ev: self.set_mode(ev.target.value))
        self.f_verify = gui.add_folder("Verify")
        with self.f_verify:
            self.verify = VerifyView(app, client, self.reviewer)
        self.f_annotate = gui.add_folder("Annotate", visible=False)
        with self.f_annotate:
            self.annotate = AnnotateView(app, client, self.reviewer)
        self.f_dash = gui.add_folder("Dashboard", visible=False)
        with self.f_dash:
            self.b_dash = gui.add_button("Refresh dashboard")
            self.dash = gui.add_html("")
        self.b_dash.on_click(lambda _: self.refresh_dashboard())
        with gui.add_folder("Retrain"):
            self.job_bar = gui.add_progress_bar(0.0, animated=False)
            self.job_md = gui.add_markdown("")
            self.b_retrain = gui.add_button("Retrain: finish round, train next detector", icon=viser.Icon.REFRESH)
            self.b_next_round = gui.add_button("Start next round (new queue)", icon=viser.Icon.PLAYER_PLAY,
                                               disabled=True)
        self.b_retrain.on_click(lambda _: self.start_job("retrain"))
        self.b_next_round.on_click(lambda _: self.start_job("next_round"))
        self._commands()
        app.jobs.listeners.append(self.on_job)
        app.jobs.on_done.append(self.on_job_done)
        self.on_job(app.jobs.state)
        self.verify.refresh()

    def _commands(self) -> None:
        gui = self.client.gui
        table = [
            ("Accept", "Y", lambda: self.verify.verdict("accept") if self.mode == "Verify" else None),
            ("Reject", "N", lambda: self.verify.verdict("reject") if self.mode == "Verify" else None),
            ("Skip", "K", lambda: self.verify.verdict("skip") if self.mode == "Verify" else None),
            ("Undo", "U", lambda: self.verify.undo() if self.mode == "Verify" else self.annotate.undo()
             if self.mode == "Annotate" else None),
            ("Raw detections", "R", lambda: self.verify.toggle_detections() if self.mode == "Verify" else None),
            ("Next view", "V", lambda: self.verify.next_zoom() if self.mode == "Verify" else
             self.annotate.next_view(1) if self.mode == "Annotate" else None),
            ("Enlarge the worst view", "Z", lambda: self.verify.enlarge_worst() if self.mode == "Verify" else None),
            ("Correct the next joint", "J", lambda: self.verify.next_joint(1) if self.mode == "Verify" else None),
            ("Next click occluded", "O", lambda: self.annotate.mark_occluded() if self.mode == "Annotate" else None),
            ("Joint absent", "X", lambda: self.annotate.mark_absent() if self.mode == "Annotate" else None),
        ]
        from core.skeleton import FINGER_NAMES

        for i, name in enumerate(FINGER_NAMES):
            # Keys act only in the mode they belong to: 1-5 in Annotate must not tick Verify's finger boxes.
            table.append((f"Toggle {name} reject", str(i + 1),
                          lambda i=i: self.verify.toggle_finger(i) if self.mode == "Verify" else None))
        table.append(("Correct the previous joint", ("J", "shift"),
                      lambda: self.verify.next_joint(-1) if self.mode == "Verify" else None))
        table.append(("Previous view of the frame", ("V", "shift"),
                      lambda: self.annotate.next_view(-1) if self.mode == "Annotate" else None))
        self.commands = []
        for label, key, fn in table:
            key, modifier = key if isinstance(key, tuple) else (key, None)
            cmd = gui.add_command(label, hotkey=key, modifier=modifier)
            cmd.on_trigger(lambda _ev, fn=fn: self._safe(fn))
            self.commands.append(cmd)

    def _safe(self, fn) -> None:
        try:
            fn()
        except Exception as exc:  # keep the browser usable; show what went wrong
            traceback.print_exc()
            self.client.add_notification("Error", f"{type(exc).__name__}: {exc}", color="red", auto_close_seconds=6)

    def set_mode(self, mode: str) -> None:
        self.mode = mode
        self.f_verify.visible = mode == "Verify"
        self.f_annotate.visible = mode == "Annotate"
        self.f_dash.visible = mode == "Dashboard"
        self.verify.set_visible(mode == "Verify")
        self.annotate.set_visible(mode == "Annotate")
        if mode == "Dashboard":
            self.refresh_dashboard()
        elif mode == "Verify":
            self.verify._camera_set = False
            self.verify.redraw()
        elif mode == "Annotate" and self.annotate.image is None:
            self.annotate.open_first()

    def refresh_dashboard(self) -> None:
        self._safe(lambda: setattr(self.dash, "content", dashboard_html(self.app)))

    # -- jobs -------------------------------------------------------------------------------------------------------
    def start_job(self, kind: str) -> None:
        if self.app.read_only:
            self.client.add_notification("Read-only store", READ_ONLY_NOTE, color="yellow", auto_close_seconds=5)
            return
        rnd = self.app.current_round()
        if kind == "retrain" and rnd is None:
            self.client.add_notification("No round", "start a round first", color="red", auto_close_seconds=4)
            return
        if not self.app.jobs.start(kind, rnd.index if (kind == "retrain" and rnd is not None) else None):
            self.client.add_notification("Busy", "a job is already running", color="yellow", auto_close_seconds=3)

    def on_job(self, st: JobState) -> None:
        self.job_bar.value = round(100.0 * st.fraction, 1)
        text = st.summary()
        if not st.running and not st.error and st.kind == "retrain" and st.result:
            m = st.result.get("metrics", {})
            b, a = pck_of(m, "pck_before"), pck_of(m, "pck_after")
            text += (f"  \nround {st.result['round_index']} finished · PCK@0.2 before "
                     f"{'–' if b is None else f'{b:.3f}'} → after {'–' if a is None else f'{a:.3f}'}")
            val = validation_summary(m)
            if val:
                text += f"  \nvalidation on held-out labels: {markdown_text(val)}"
        self.job_md.content = text
        self.b_retrain.disabled = st.running or self.app.read_only
        rnd = self.app.current_round()
        self.b_next_round.disabled = (st.running or self.app.read_only or rnd is None
                                      or rnd.status != RoundStatus.FINISHED)

    def on_job_done(self, st: JobState) -> None:
        if not st.error or st.kind == "retrain":
            self._safe(self.verify.refresh)
        if self.mode == "Dashboard":
            self.refresh_dashboard()

    def close(self) -> None:
        for lst, fn in ((self.app.jobs.listeners, self.on_job), (self.app.jobs.on_done, self.on_job_done)):
            if fn in lst:
                lst.remove(fn)
        self.verify.stop()  # no heartbeat after the release below
        fr = self.verify.frame
        if fr is not None and not self.app.read_only:  # a closed tab keeps no claim: the frame goes back at once
            try:
                self.app.store.release_candidate(fr.candidate.id, self.verify.reviewer)
            except Exception:  # noqa: BLE001 - the store may be closing with the server
                traceback.print_exc()


class UIServer:
    """`UIServer(store, host, port, access=...).start()`; `.server` is the viser server, `.app` the shared state.

    access: the tokens a browser must present (app.ui.access); None: the rule for `host` (a generated token beyond
    loopback, see `url_to_open`; none on loopback)."""

    def __init__(self, store, host: str = "127.0.0.1", port: int = 8080, *, access: Access | None = None,
                 **app_kwargs):
        if not is_loopback(host):
            print(f"warning: serving on {host}: browsers need the access token, but the traffic (token and images) "
                  "is plain HTTP; on a network you do not trust put an HTTPS proxy or an SSH tunnel in front",
                  file=sys.stderr)
        self.app = App(store, **app_kwargs)
        self.host, self.port = host, port
        self.access = access if access is not None else access_for(host)
        self.server: viser.ViserServer | None = None
        self.clients: dict[int, ClientUI] = {}
        self._lock = threading.Lock()

    def start(self) -> UIServer:
        self.server = start_viser(self.host, self.port, self.access)
        self.server.gui.configure_theme(dark_mode=True, show_logo=False)
        self.server.scene.set_up_direction("-y")

        @self.server.on_client_connect
        def _(client: viser.ClientHandle) -> None:
            name = reviewer_of(self.access, self.server, client.client_id)
            if name is None and self.access is not None:  # a shared token: the reviewer says who they are
                name = stored_login(client)
                if name is None:
                    LoginForm(client, lambda n: self._open(client, n))
                    return
            self._open(client, name)

        @self.server.on_client_disconnect
        def _(client: viser.ClientHandle) -> None:
            with self._lock:
                ui = self.clients.pop(client.client_id, None)
            if ui is not None:
                ui.close()

        return self

    def _open(self, client: viser.ClientHandle, reviewer: str | None) -> None:
        """Build the review GUI of a connected browser (reviewer None: the browser's own id)."""
        try:
            ui = ClientUI(self.app, client, reviewer)
        except Exception:
            traceback.print_exc()
            raise
        with self._lock:
            self.clients[client.client_id] = ui
        if client.client_id not in self.server.get_clients():  # it left while the GUI was built (after a login)
            with self._lock:
                left = self.clients.pop(client.client_id, None)
            if left is not None:  # whoever takes it out of `clients` closes it, once
                left.close()

    @property
    def url(self) -> str:
        host = browser_host(self.host)
        port = self.server.get_port() if self.server is not None else self.port
        return f"http://{host}:{port}/"

    @property
    def url_to_open(self) -> str:
        """The URL a reviewer opens: with the shared token, if there is one (a tokens file's are never printed)."""
        return url_with_token(self.url, self.access)

    def stop(self) -> None:
        with self._lock:
            uis = list(self.clients.values())
        for ui in uis:  # no lease heartbeats against a store that closes after the server
            ui.verify.stop()
        if self.server is not None:
            self.server.stop()
