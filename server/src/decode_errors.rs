//! Malformed request messages are bad input. tonic's prost codec answers a message it cannot
//! decode (a `string` field that is not UTF-8, a field cut short) with INTERNAL ("failed to
//! decode Protobuf message: …"), and a request body that ends inside a message (half sent) with
//! INTERNAL ("Unexpected EOF decoding stream."); the server is not at fault, so this layer rewrites that answer
//! to INVALID_ARGUMENT with the same message. Unary calls answer such an error in the response
//! headers (trailers-only), which is where the layer looks; a malformed message inside a stream
//! reaches the handler, which maps it with [`as_invalid_argument`].
use tonic::{Code, Status};

/// How tonic's prost codec starts the message of a decode failure.
pub const DECODE_ERROR_PREFIX: &str = "failed to decode Protobuf message";

/// How tonic's codec words a request body that ends inside a message.
pub const TRUNCATED_MESSAGE: &str = "Unexpected EOF decoding stream";

/// Whether `status` is the codec's answer to a request message it could not decode.
pub fn is_decode_error(code: Code, message: &str) -> bool {
    code == Code::Internal
        && (message.starts_with(DECODE_ERROR_PREFIX) || message.starts_with(TRUNCATED_MESSAGE))
}

/// `status` as INVALID_ARGUMENT where it is a decode failure of the request; unchanged otherwise.
pub fn as_invalid_argument(status: Status) -> Status {
    if is_decode_error(status.code(), status.message()) {
        Status::invalid_argument(format!("malformed request: {}", status.message()))
    } else {
        status
    }
}

/// Rewrites a trailers-only decode-failure answer to INVALID_ARGUMENT (the message is kept;
/// `grpc-message` is percent-encoded, so it is read back through tonic).
pub fn rewrite<B>(mut response: http::Response<B>) -> http::Response<B> {
    let headers = response.headers_mut();
    let decode_error =
        Status::from_header_map(headers).is_some_and(|s| is_decode_error(s.code(), s.message()));
    if decode_error {
        headers.insert("grpc-status", http::HeaderValue::from_static("3"));
    }
    response
}

/// The layer that applies [`rewrite`] to every response of the server.
pub fn layer<B>() -> tower::util::MapResponseLayer<fn(http::Response<B>) -> http::Response<B>> {
    tower::util::MapResponseLayer::new(rewrite::<B> as fn(http::Response<B>) -> http::Response<B>)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_decode_failure_becomes_invalid_argument() {
        let r = |code: &'static str, msg: &'static str| {
            let mut r = http::Response::new(());
            r.headers_mut()
                .insert("grpc-status", http::HeaderValue::from_static(code));
            r.headers_mut()
                .insert("grpc-message", http::HeaderValue::from_static(msg));
            rewrite(r).headers()["grpc-status"].clone()
        };
        // As tonic writes it: percent-encoded.
        assert_eq!(
            r("13", "failed%20to%20decode%20Protobuf%20message:%20bad"),
            "3"
        );
        assert_eq!(r("13", "Unexpected%20EOF%20decoding%20stream."), "3");
        assert_eq!(r("13", "inference%20failed:%20shape"), "13");
        assert_eq!(r("8", "failed%20to%20decode%20Protobuf%20message"), "8");
        let s = as_invalid_argument(Status::internal("failed to decode Protobuf message: bad"));
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().contains("bad"));
        assert_eq!(
            as_invalid_argument(Status::internal("other")).code(),
            Code::Internal
        );
    }
}
