// The built-in mkdocs theme shows ```mermaid fences as code (GitHub draws them itself): draw them here.
// Loaded as a module from a CDN, as the theme loads highlight.js; offline, the import fails first and
// the diagram's source stays on the page.
import mermaid from "https://cdn.jsdelivr.net/npm/mermaid@11/dist/mermaid.esm.min.mjs";

for (const code of document.querySelectorAll("pre > code.language-mermaid")) {
  const diagram = document.createElement("pre");
  diagram.className = "mermaid";
  diagram.textContent = code.textContent;
  code.parentElement.replaceWith(diagram);
}
mermaid.initialize({ startOnLoad: false });
await mermaid.run();
