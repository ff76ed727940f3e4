// Draws every plot of a page from the JSON spec next to its container (offline: Plotly is local).
"use strict";
(function () {
  var specs = document.querySelectorAll('script[type="application/json"][data-plot]');
  var drawn = 0;
  specs.forEach(function (el) {
    var id = el.getAttribute("data-plot");
    var spec = JSON.parse(el.textContent);
    var config = { responsive: true, displaylogo: false, scrollZoom: false };
    Plotly.newPlot(id, spec.data, spec.layout, config).then(function () {
      drawn += 1;
      if (drawn === specs.length) document.body.setAttribute("data-plots-ready", String(drawn));
    });
  });
  if (specs.length === 0) document.body.setAttribute("data-plots-ready", "0");
})();
