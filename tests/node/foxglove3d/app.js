// Browser side of render.mjs (see there): mounts Foxglove Studio's own App from
// @foxglove/studio-base's prebuilt bundle (window globals, set by assets/index.js) with an
// in-memory layout store that holds the one layout render.mjs passed in window.EVALHARNESS, and
// an in-memory app configuration. The replay file comes in through Studio's "remote-file" data
// source (the ds= / ds.url= deep link in the page's address), so Studio's own MCAP reader, JSON
// message decoding, 3D panel (ThreeDeeRender: SceneEntities, FrameTransforms) and WebGL
// renderer draw it.
/* global React, ReactDOM */
(function () {
  const config = window.EVALHARNESS;
  const now = new Date().toISOString();
  const layouts = new Map();
  const key = (namespace, id) => namespace + "\u0000" + id;
  const ours = (namespace) => ({
    id: config.layoutId,
    name: "evalharness replay",
    permission: "CREATOR_WRITE",
    baseline: { data: config.layout, savedAt: now },
    working: undefined,
    syncInfo: undefined,
  });
  // Studio asks for its layouts under a namespace of its own choosing ("local" without a
  // signed-in user): the one layout is in every namespace.
  const layoutStorage = {
    async list(namespace) {
      const mine = [...layouts.entries()]
        .filter(([k]) => k.startsWith(namespace + "\u0000"))
        .map(([, v]) => v);
      return mine.some((l) => l.id === config.layoutId) ? mine : [ours(namespace), ...mine];
    },
    async get(namespace, id) {
      return layouts.get(key(namespace, id)) ?? (id === config.layoutId ? ours(namespace) : undefined);
    },
    async put(namespace, layout) {
      layouts.set(key(namespace, layout.id), layout);
      return layout;
    },
    async delete(namespace, id) {
      layouts.delete(key(namespace, id));
    },
    async migrateUnnamespacedLayouts() {},
    async importLayouts() {},
  };

  const settings = new Map(
    Object.entries({
      colorScheme: "light",
      "telemetry.telemetryEnabled": false,
      "telemetry.crashReportingEnabled": false,
      "updates.enabled": false,
      hideSignInPrompt: true,
      launchPreference: "web",
      "ui.open-dialog-startup": false,
      language: "en",
      "time.format": "SEC",
      timezone: "UTC",
    }),
  );
  const listeners = new Map();
  const appConfiguration = {
    get: (k) => settings.get(k),
    async set(k, v) {
      settings.set(k, v);
      for (const fn of listeners.get(k) ?? []) {
        fn(v);
      }
    },
    addChangeListener(k, fn) {
      listeners.set(k, [...(listeners.get(k) ?? []), fn]);
    },
    removeChangeListener(k, fn) {
      listeners.set(
        k,
        (listeners.get(k) ?? []).filter((f) => f !== fn),
      );
    },
  };

  const dataSources = [new window.RemoteDataSourceFactory()];
  const root = document.getElementById("root");
  window.initI18n().then(() => {
    ReactDOM.render(
      React.createElement(window.App, {
        deepLinks: [window.location.href],
        appConfiguration,
        dataSources,
        layoutStorage,
        extensionLoaders: [],
        enableLaunchPreferenceScreen: false,
        enableGlobalCss: true,
      }),
      root,
    );
  });
})();
