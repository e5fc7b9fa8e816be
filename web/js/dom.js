// Building the page: every server string reaches it through h() as text, never as markup.

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => [...root.querySelectorAll(sel)];

// Every server string reaches the page through here, as text: h('td', {}, name) makes a
// text node of name, whatever it holds. Props set DOM properties (`className`, `href`),
// `dataset` entries and listeners (`onclick`); children are nodes, strings or arrays.
export function h(tag, props = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'dataset') Object.assign(el.dataset, v);
    else if (k.startsWith('on')) el.addEventListener(k.slice(2), v);
    else el[k] = v;
  }
  el.append(...children.flat(Infinity).filter(c => c !== null && c !== undefined && c !== false).map(c => c instanceof Node ? c : String(c)));
  return el;
}
export const fill = (el, ...children) => { el.replaceChildren(...children.flat(Infinity)); return el; };
export const options = names => names.map(n => h('option', { value: n }, n));
export function num(v) { return v === '' || v === undefined ? undefined : Number(v); }

export function colour(i) {
  const h = (i * 137.508) % 360;
  return `hsl(${h}, 75%, 60%)`;
}

// A form's errors: the API names the field (`robots: …`), shown beside its input.
export function clearErrors(form) {
  $$('.field-error', form).forEach(e => e.remove());
  $$('.invalid', form).forEach(e => e.classList.remove('invalid'));
  $('.error', form).textContent = '';
}
export function showError(form, err) {
  const m = /^([a-z_]+)(\[\d+\])?(\.[a-z_]+)?: (.*)$/.exec(err.message || '');
  const input = m && $(`[data-field="${m[1]}"]`, form);
  if (input) {
    input.classList.add('invalid');
    const note = document.createElement('span');
    note.className = 'field-error'; note.textContent = m[4];
    input.closest('label').appendChild(note);
  } else {
    $('.error', form).textContent = err.message;
  }
}

// A row of a job table: id, what it is, progress, status (and error), an open button.
export function jobRow(job, what, open) {
  return h('tr', { dataset: { id: job.id } }, h('td', {}, job.id), what.map(v => h('td', {}, v)),
    h('td', {}, h('progress', { max: 1, value: job.progress })), h('td', {}, job.status + (job.error ? `: ${job.error}` : '')),
    h('td', {}, h('button', { onclick: open }, 'open')));
}

export function table(columns, rows) {
  return h('table', {}, h('thead', {}, h('tr', {}, columns.map(c => h('th', {}, c)))), h('tbody', {}, rows));
}
