//! `GET /api/events`: the status document again on every change, as Server-Sent Events.

use super::api::web_status;
use super::AppState;
use axum::extract::State;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures_util::Stream;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

/// A burst of changes (a print's layers, a claim's transitions) becomes one event.
const COALESCE: Duration = Duration::from_millis(250);

/// Each event is `event: status` with the `GET /api/status` document; the first is sent at once.
pub(crate) async fn events(
    State(st): State<Arc<AppState>>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let rx = st.farm.status.subscribe();
    let stream = futures_util::stream::unfold((rx, st, true), |(mut rx, st, first)| async move {
        if !first {
            tokio::select! {
                changed = rx.changed() => changed.ok()?,
                _ = st.shutdown.cancelled() => return None,
            }
            tokio::time::sleep(COALESCE).await;
            rx.borrow_and_update();
        }
        let doc = {
            let st = st.clone();
            tokio::task::spawn_blocking(move || web_status(&st)).await.ok()?
        };
        let event = Event::default().event("status").json_data(doc).ok()?;
        Some((Ok(event), (rx, st, false)))
    });
    Sse::new(stream).keep_alive(KeepAlive::default())
}
