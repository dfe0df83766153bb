// A small, safe Markdown renderer for the recipe: headings (#, ##, ###), bullet lists (- or *),
// numbered lists (1.), paragraphs, **bold** and `code`. It builds DOM nodes and sets only
// textContent, so nothing in the text can become HTML or script.

function inline(parent, text) {
  // **bold** and `code`; everything else is plain text
  const re = /(\*\*([^*]+)\*\*|`([^`]+)`)/g;
  let last = 0, m;
  while ((m = re.exec(text)) !== null) {
    if (m.index > last) parent.appendChild(document.createTextNode(text.slice(last, m.index)));
    const el = document.createElement(m[2] !== undefined ? "strong" : "code");
    el.textContent = m[2] !== undefined ? m[2] : m[3];
    parent.appendChild(el);
    last = re.lastIndex;
  }
  if (last < text.length) parent.appendChild(document.createTextNode(text.slice(last)));
}

export function renderMarkdown(text, container) {
  container.replaceChildren();
  let list = null, para = null;
  const close = () => { list = null; para = null; };
  for (const raw of String(text).split(/\r?\n/)) {
    const line = raw.trimEnd();
    let m;
    if (!line.trim()) { close(); continue; }
    if ((m = line.match(/^(#{1,3})\s+(.*)$/))) {
      close();
      const h = document.createElement(`h${m[1].length + 2}`);  // # -> h3: inside the page's h2
      inline(h, m[2]);
      container.appendChild(h);
    } else if ((m = line.match(/^\s*(?:[-*]|(\d+)\.)\s+(.*)$/))) {
      const tag = m[1] !== undefined ? "ol" : "ul";
      if (!list || list.tagName.toLowerCase() !== tag) {
        para = null;
        list = document.createElement(tag);
        if (tag === "ol" && m[1] !== "1") list.start = Number(m[1]);
        container.appendChild(list);
      }
      const li = document.createElement("li");
      inline(li, m[2]);
      list.appendChild(li);
    } else if (list && /^\s+\S/.test(raw)) {  // a list item's continuation line
      inline(list.lastElementChild, " " + line.trim());
    } else {
      list = null;
      if (!para) { para = document.createElement("p"); container.appendChild(para); }
      else para.appendChild(document.createTextNode(" "));
      inline(para, line.trim());
    }
  }
}
