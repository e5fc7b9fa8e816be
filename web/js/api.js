// The REST API's client: the bearer token (asked for once, kept in this tab), JSON calls
// with the API's error shape, Server-Sent Events over fetch, and files that need the token.

// With `--token`, the server wants a bearer token on /api: asked for once, kept in this tab.
export const TOKEN_KEY = 'mapswarm-token';
function authHeaders(extra = {}) {
  const token = sessionStorage.getItem(TOKEN_KEY);
  return token ? { ...extra, authorization: `Bearer ${token}` } : extra;
}

export async function authFetch(path, opts = {}, retried = false) {
  const res = await fetch(path, { ...opts, headers: authHeaders(opts.headers || {}) });
  if (res.status === 401 && !retried) {
    const token = window.prompt('This mapswarm server needs its access token:');
    if (token) {
      sessionStorage.setItem(TOKEN_KEY, token.trim());
      return authFetch(path, opts, true);
    }
  }
  return res;
}

export async function api(path, opts = {}) {
  const res = await authFetch(path, opts);
  const type = res.headers.get('content-type') || '';
  const body = type.includes('json') ? await res.json() : await res.text();
  if (!res.ok) {
    const err = new Error(body && body.error ? body.error.message : `HTTP ${res.status}`);
    err.code = body && body.error ? body.error.code : 'http'; err.status = res.status;
    throw err;
  }
  return body;
}

// Server-Sent Events over fetch (EventSource cannot send the token): calls on[event](data).
export function streamEvents(path, on) {
  const abort = new AbortController();
  (async () => {
    try {
      const res = await authFetch(path, { signal: abort.signal });
      if (!res.ok || !res.body) { if (on.error) on.error(); return; }
      const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = '';
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value;
        let cut;
        while ((cut = buffer.indexOf('\n\n')) >= 0) {
          const block = buffer.slice(0, cut); buffer = buffer.slice(cut + 2);
          let event = 'message', data = '';
          for (const line of block.split('\n')) {
            if (line.startsWith('event:')) event = line.slice(6).trim();
            else if (line.startsWith('data:')) data += line.slice(5).replace(/^ /, '');
          }
          if (data && on[event]) on[event](data);
        }
      }
    } catch (e) { if (!abort.signal.aborted && on.error) on.error(); }
  })();
  return { close: () => abort.abort() };
}

// An image or a download that needs the token: fetched, then handed over as a blob URL.
export async function blobUrl(path) {
  const res = await authFetch(path);
  if (!res.ok) throw new Error(`HTTP ${res.status}`);
  return URL.createObjectURL(await res.blob());
}

export const hasToken = () => !!sessionStorage.getItem(TOKEN_KEY);

export const postJson = (path, body) => api(path, { method: 'POST', headers: { 'content-type': 'application/json' }, body: JSON.stringify(body) });
