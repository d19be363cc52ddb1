// MathJax 3 for pymdownx.arithmatex (generic mode): \( \) inline, \[ \] and $$ $$ display.
// The MathJax script itself is copied into site/assets/mathjax at build time, so the maths
// render offline too. (The site does not use Material's instant navigation: every page is a
// full load and MathJax typesets it once.)
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"]],
    displayMath: [["\\[", "\\]"]],
    processEscapes: true,
    processEnvironments: true,
  },
  options: {
    ignoreHtmlClass: ".*|",
    processHtmlClass: "arithmatex",
  },
};
