// Typeset the formulas that pymdownx.arithmatex (generic mode) leaves in <span|div class="arithmatex">, with the
// KaTeX that scripts/setup.sh copies into docs/assets/katex (no CDN: the site reads offline).
document$.subscribe(() => {
  for (const element of document.querySelectorAll(".arithmatex")) {
    const display = element.tagName === "DIV";
    const tex = element.textContent.trim().replace(/^\\[\[(]/, "").replace(/\\[\])]$/, "");
    katex.render(tex, element, { displayMode: display, throwOnError: false });
  }
});
