//! Google Drive's answer to a large file: an HTML page ("can't scan this file for
//! viruses") instead of the file. The file is the response that carries
//! `Content-Disposition`; the page links to it either as `href="/uc?export=download…"`
//! or as a `form#download-form` whose hidden inputs (`id`, `export`, `confirm`, `uuid`)
//! make the query (as gdown reads it: wkentaro/gdown@a59d00d gdown/download.py L34-76).

/// Whether a response is Drive's confirmation page rather than the file.
pub(crate) fn is_confirmation_page(content_type: Option<&str>, content_disposition: Option<&str>) -> bool {
    content_disposition.is_none() && content_type.is_some_and(|t| t.starts_with("text/html"))
}

/// The URL the page's download link or form leads to, resolved against `page_url`.
pub(crate) fn confirm_url(html: &str, page_url: &str) -> Option<String> {
    if let Some(start) = html.find("href=\"/uc?export=download") {
        let rest = &html[start + "href=\"".len()..];
        let link = unescape(&rest[..rest.find('"')?]);
        return Some(format!("{}{link}", origin(page_url)?));
    }
    let form_start = html.find("id=\"download-form\"")?;
    let tag_start = html[..form_start].rfind("<form")?;
    let form_tag = &html[tag_start..tag_start + html[tag_start..].find('>')?];
    let action = unescape(&attribute(form_tag, "action")?);
    let body_end = html[tag_start..].find("</form>").map_or(html.len(), |e| tag_start + e);
    let mut query = Vec::new();
    for input in html[tag_start..body_end].split("<input").skip(1) {
        let tag = &input[..input.find('>').unwrap_or(input.len())];
        if attribute(tag, "type").as_deref() != Some("hidden") {
            continue;
        }
        if let (Some(name), Some(value)) = (attribute(tag, "name"), attribute(tag, "value")) {
            query.push(format!("{}={}", encode(&unescape(&name)), encode(&unescape(&value))));
        }
    }
    let action = if action.starts_with('/') { format!("{}{action}", origin(page_url)?) } else { action };
    Some(format!("{action}?{}", query.join("&")))
}

/// `name="value"` (or single quotes) inside one tag.
fn attribute(tag: &str, name: &str) -> Option<String> {
    for quote in ['"', '\''] {
        let key = format!(" {name}={quote}");
        if let Some(i) = tag.find(&key) {
            let rest = &tag[i + key.len()..];
            return Some(rest[..rest.find(quote)?].to_string());
        }
    }
    None
}

/// `scheme://host[:port]` of a URL.
fn origin(url: &str) -> Option<String> {
    let (scheme, rest) = url.split_once("://")?;
    let host = rest.split(['/', '?']).next()?;
    Some(format!("{scheme}://{host}"))
}

fn unescape(s: &str) -> String {
    s.replace("&amp;", "&").replace("&#39;", "'").replace("&quot;", "\"")
}

/// Percent-encodes what a query value may not hold as it is.
fn encode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_link_and_the_form_of_a_confirmation_page_give_the_file_s_url() {
        let page = r#"<html><a id="uc-download-link" href="/uc?export=download&amp;confirm=t0K&amp;id=ABC">Download anyway</a></html>"#;
        assert_eq!(
            confirm_url(page, "https://drive.google.com/uc?export=download&id=ABC").unwrap(),
            "https://drive.google.com/uc?export=download&confirm=t0K&id=ABC"
        );
        let form = r#"<form id="download-form" action="https://drive.usercontent.google.com/download" method="get">
            <input type="submit" value="Download anyway"/><input type="hidden" name="id" value="ABC">
            <input type="hidden" name="export" value="download"><input type="hidden" name="confirm" value="t">
            <input type="hidden" name="uuid" value="u 1"></form>"#;
        assert_eq!(
            confirm_url(form, "https://drive.google.com/uc?id=ABC").unwrap(),
            "https://drive.usercontent.google.com/download?id=ABC&export=download&confirm=t&uuid=u%201"
        );
        assert_eq!(confirm_url("<html>Quota exceeded</html>", "https://drive.google.com/uc"), None);
        assert!(is_confirmation_page(Some("text/html; charset=utf-8"), None));
        assert!(!is_confirmation_page(Some("text/html"), Some("attachment; filename=model.pt")));
    }
}
