//! A minimal HTTP/1.1 client for what the benches read from the services' admin and metrics endpoints
//! (and the tests from the servers they start): one request per connection, the status and the body,
//! chunked bodies decoded. Nothing here needs TLS or a runtime.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

/// One request on a fresh connection to `address` (`host:port`): the status and the body.
pub fn request(
    address: &str,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> Result<(u16, String), String> {
    let mut stream = TcpStream::connect(address).map_err(|e| format!("{address}: {e}"))?;
    stream.set_read_timeout(Some(Duration::from_secs(30))).map_err(|e| e.to_string())?;
    let mut request = format!("{method} {path} HTTP/1.1\r\nhost: {address}\r\nconnection: close\r\n");
    for (name, value) in headers {
        request.push_str(&format!("{name}: {value}\r\n"));
    }
    request.push_str(&format!("content-length: {}\r\n\r\n{body}", body.len()));
    // A server may answer (413) and close before it has read a large body.
    let _ = stream.write_all(request.as_bytes());
    let mut response = Vec::new();
    let _ = stream.read_to_end(&mut response);
    let text = String::from_utf8_lossy(&response).to_string();
    let status = text.split(' ').nth(1).and_then(|s| s.parse().ok()).ok_or_else(|| format!("no status in {text:?}"))?;
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let chunked = head.lines().any(|l| l.eq_ignore_ascii_case("transfer-encoding: chunked"));
    Ok((status, if chunked { dechunk(body)? } else { body.to_string() }))
}

/// The body of `GET path` from `address`; a status other than 200 is an error.
pub fn get(address: &str, path: &str) -> anyhow::Result<String> {
    match request(address, "GET", path, &[], "").map_err(anyhow::Error::msg)? {
        (200, body) => Ok(body),
        (status, body) => anyhow::bail!("GET {path} from {address}: HTTP {status}: {body}"),
    }
}

/// A chunked body's content: each chunk's hexadecimal size line, then that many bytes, to a chunk of 0.
fn dechunk(mut body: &str) -> Result<String, String> {
    let mut content = String::new();
    loop {
        let (size, rest) = body.split_once("\r\n").ok_or("a chunk without its size line")?;
        let size = usize::from_str_radix(size.split(';').next().unwrap_or_default().trim(), 16)
            .map_err(|e| format!("a chunk size {size:?}: {e}"))?;
        if size == 0 {
            return Ok(content);
        }
        content.push_str(rest.get(..size).ok_or("a chunk cut short")?);
        body = rest.get(size..).and_then(|r| r.strip_prefix("\r\n")).ok_or("a chunk without its end")?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chunked_body_is_decoded_and_a_broken_one_refused() {
        assert_eq!(dechunk("4\r\nWiki\r\n6\r\npedia \r\n0\r\n\r\n").as_deref(), Ok("Wikipedia "));
        assert!(dechunk("4\r\nWi").is_err());
        assert!(dechunk("zz\r\n").is_err());
    }
}
