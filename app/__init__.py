"""The inspection app: a viser web viewer over the detector and a nuScenes frame browser, a headless
Open3D PNG renderer for CI and reports, and a native Open3D desktop viewer.

Module map: `prediction` (model settings in, predictions out), `models` (which weights back each
toggle combination), `frame_source` (frames with an LRU cache), `inference` (background worker, latest
request wins, per-(frame, settings) cache, low-priority work that requests preempt), `controller` (one
frontend's wanted vs shown detections, shared by all three frontends), `context` (what the frontends of
a process share; the start-up warm-up of every zoo model), `ablation` (the live ablation: every variant's
scene metrics in the background, its table and chart), `client_state` (one browser tab's settings),
`scene_draw` / `gates` / `metrics_panel` / `compare` / `export` (what a tab shows), `panels` (the web
viewer's GUI folders), `viewer_session` (one tab), `server` (the one owner of the viser server),
`offscreen` / `headless` (PNG export), `desktop` (Open3D window). The command lines live in `commands/`.
"""
