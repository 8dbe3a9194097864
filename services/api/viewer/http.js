// Every request of the viewer goes through apiFetch, which adds the operator's API key
// (Authorization: Bearer ...). The key comes from the address's fragment (#key=smk_..., never sent to the
// server; removed from the address bar at once) or from the panel, and is kept for this tab only.

const STORE = 'sonarmap.apiKey';
let apiKey = null;
let authListener = null;

export function initKey() {
  const match = /(?:^#|&)key=([^&]+)/.exec(location.hash);
  if (match) {
    apiKey = decodeURIComponent(match[1]);
    sessionStorage.setItem(STORE, apiKey);
    history.replaceState(null, '', location.pathname + location.search);
  } else {
    apiKey = sessionStorage.getItem(STORE);
  }
  return apiKey;
}

export function setKey(key) {
  apiKey = key || null;
  if (apiKey) sessionStorage.setItem(STORE, apiKey);
  else sessionStorage.removeItem(STORE);
}

/** listener(status, write) on every 401 or 403; write: the request was not a GET (an open-read server still
 * wants a key for plans). */
export function onAuthProblem(listener) {
  authListener = listener;
}

export async function apiFetch(url, init = {}) {
  const headers = new Headers(init.headers || {});
  if (apiKey) headers.set('Authorization', `Bearer ${apiKey}`);
  const resp = await fetch(url, { ...init, headers });
  const write = (init.method || 'GET').toUpperCase() !== 'GET';
  if ((resp.status === 401 || resp.status === 403) && authListener) authListener(resp.status, write);
  return resp;
}
