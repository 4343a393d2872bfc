//! A schema of its own in the machine's PostgreSQL for each test, dropped when the test ends.

use std::sync::atomic::{AtomicU32, Ordering};

/// The database the tests use (trust auth on loopback).
pub const URL: &str = "postgres://postgres@127.0.0.1:5432/test";

static N: AtomicU32 = AtomicU32::new(0);

/// Run `sql` on a connection of its own and return the rows (blocking; on a thread of its own, so
/// async tests may call it too).
pub fn sql(sql: &str) -> Vec<tokio_postgres::Row> {
    let sql = sql.to_string();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async {
            let (c, conn) = tokio_postgres::connect(URL, tokio_postgres::NoTls)
                .await
                .expect("PostgreSQL on 127.0.0.1:5432");
            tokio::spawn(conn);
            c.query(&sql, &[]).await.unwrap_or_else(|e| panic!("{sql}: {e}"))
        })
    })
    .join()
    .unwrap()
}

/// A fresh schema name, dropped (with everything in it) on drop.
pub struct Schema(pub String);

impl Schema {
    /// `<prefix>_<pid>_<n>`, not yet created (the queue creates it).
    pub fn new(prefix: &str) -> Schema {
        let name = format!("{prefix}_{}_{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed));
        sql(&format!("DROP SCHEMA IF EXISTS {name} CASCADE"));
        Schema(name)
    }

    /// One integer (count, max, …) from `query`, with `{s}` standing for the schema.
    pub fn count(&self, query: &str) -> i64 {
        sql(&query.replace("{s}", &self.0))[0].get::<_, i64>(0)
    }
}

impl Drop for Schema {
    fn drop(&mut self) {
        sql(&format!("DROP SCHEMA IF EXISTS {} CASCADE", self.0));
    }
}
