// MathJax for the tutorial notebooks' markdown cells, which write LaTeX between $...$ and $$...$$
// (the other pages write their equations as plain text). <pre> and <code> are never typeset.
window.MathJax = {
  tex: {
    inlineMath: [["$", "$"], ["\\(", "\\)"]],
    displayMath: [["$$", "$$"], ["\\[", "\\]"]],
    processEscapes: true,
  },
  options: {
    ignoreHtmlClass: "highlight|jp-OutputArea-output",
  },
};
