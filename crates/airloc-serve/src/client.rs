//! A blocking client of the service over real sockets, for the load generator, the soak and the
//! tests: [`ureq`]'s agent (kept-alive connections, HTTP/1.1), every status returned as an
//! answer rather than an error.

use std::io;
use std::net::SocketAddr;
use std::time::Duration;

/// An answer.
#[derive(Debug, Clone)]
pub struct Reply {
    /// The HTTP status.
    pub status: u16,
    /// The headers, in the order sent.
    pub headers: Vec<(String, String)>,
    /// The body's bytes.
    pub body: Vec<u8>,
}

impl Reply {
    /// The body as JSON (`Null` when it is not JSON).
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or(serde_json::Value::Null)
    }

    /// The first header of `name` (any case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
}

/// A client of one service.
pub struct Client {
    agent: ureq::Agent,
    base: String,
}

fn other(e: impl std::fmt::Display) -> io::Error {
    io::Error::other(e.to_string())
}

impl Client {
    /// A client of the service at `addr` (connections are opened as requests need them).
    pub fn connect(addr: SocketAddr) -> io::Result<Client> {
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(60)))
            .max_redirects(0)
            .build()
            .new_agent();
        Ok(Client {
            agent,
            base: format!("http://{addr}"),
        })
    }

    /// Send a request and read its answer; an empty `body` sends none. A body over 1 MiB asks
    /// `Expect: 100-continue` first, as curl does, so that a service refusing it (413) answers
    /// before it is sent rather than closing the socket under it.
    pub fn request(
        &mut self,
        method: &str,
        path: &str,
        headers: &[(&str, &str)],
        body: &[u8],
    ) -> io::Result<Reply> {
        let mut b = ureq::http::Request::builder()
            .method(method)
            .uri(format!("{}{path}", self.base));
        for (k, v) in headers {
            b = b.header(*k, *v);
        }
        if body.len() > 1 << 20
            && !headers
                .iter()
                .any(|(k, _)| k.eq_ignore_ascii_case("expect"))
        {
            b = b.header("Expect", "100-continue");
        }
        let sent = if body.is_empty() {
            self.agent.run(b.body(()).map_err(other)?)
        } else {
            self.agent.run(b.body(body).map_err(other)?)
        };
        let mut resp = sent.map_err(|e| match e {
            ureq::Error::Io(e) => e,
            e => other(e),
        })?;
        let status = resp.status().as_u16();
        let headers = resp
            .headers()
            .iter()
            .map(|(k, v)| (k.to_string(), String::from_utf8_lossy(v.as_bytes()).into()))
            .collect();
        let body = resp
            .body_mut()
            .with_config()
            .limit(1 << 30)
            .read_to_vec()
            .map_err(other)?;
        Ok(Reply {
            status,
            headers,
            body,
        })
    }

    /// JSON in, JSON out, with a bearer token when given.
    pub fn json(
        &mut self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: &serde_json::Value,
    ) -> io::Result<Reply> {
        let auth = token.map(|t| format!("Bearer {t}"));
        let mut headers = vec![("Content-Type", "application/json")];
        if let Some(a) = &auth {
            headers.push(("Authorization", a.as_str()));
        }
        let body = if body.is_null() {
            Vec::new()
        } else {
            serde_json::to_vec(body).map_err(other)?
        };
        self.request(method, path, &headers, &body)
    }
}
