//! `lidar-ins`: parses the command line (`cli`), calls the command's library function
//! (`lidar_ins::app`) and prints what it returns.

mod cli;

use anyhow::Result;
use clap::Parser;
use cli::{Cli, Cmd};
use lidar_ins::app::{eval, map_db, pki, run, stages, tools};
use serde::Serialize;

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                // gossip is off on purpose (scouting only through configured endpoints)
                "warn,zenoh::net::routing::hat::peer=error".into()
            }),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = dispatch(Cli::parse().cmd) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn print_json(v: &impl Serialize) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

fn dispatch(cmd: Cmd) -> Result<()> {
    match cmd {
        Cmd::Run(args) => print!("{}", run::run(&args.into())?),
        Cmd::Extractor {
            session,
            vehicle,
            shards,
            serve,
        } => stages::extractor(&session.with_vehicle(&vehicle), shards, serve)?,
        Cmd::MapServer {
            session,
            metrics,
            file,
            store,
        } => stages::map_server(&session.with_metrics(&metrics), file, store.as_deref())?,
        Cmd::Propagator {
            session,
            vehicle,
            stale_after_ms,
        } => stages::propagator(&session.with_vehicle(&vehicle), stale_after_ms)?,
        Cmd::Fusion {
            session,
            vehicle,
            window_ms,
            map,
            no_resume,
        } => stages::fusion(&session.with_vehicle(&vehicle), window_ms, map, no_resume)?,
        Cmd::VehicleSim {
            session,
            vehicle,
            speed,
            paced,
            shards,
        } => stages::vehicle_sim(&session.with_vehicle(&vehicle), speed, paced, shards)?,
        Cmd::Viz {
            session,
            metrics,
            vehicle,
        } => {
            let mut o = session.with_metrics(&metrics);
            o.vehicle = vehicle;
            stages::viz(&o)?
        }
        Cmd::RosBridge {
            session,
            metrics,
            vehicle,
        } => {
            let mut o = session.with_metrics(&metrics);
            o.vehicle = vehicle;
            stages::ros_bridge(&o)?
        }
        Cmd::Router { session, metrics } => stages::router(&session.with_metrics(&metrics))?,
        Cmd::Pki { identities, out } => eprintln!("{}", pki::command(&identities, &out)?),
        Cmd::MapUpdate(a) => print_json(&a.run()?)?,
        Cmd::MapHistory { store, after } => print_json(&map_db::map_history(&store, after)?)?,
        Cmd::MapRevert(a) => print_json(&a.run()?)?,
        Cmd::MapReview(a) => print_json(&a.run()?)?,
        Cmd::EvalChanges(a) => print_json(&a.run()?)?,
        Cmd::Sim {
            scenario,
            seed,
            out,
        } => eprintln!("{}", tools::sim(&scenario, seed, &out)?),
        Cmd::Replay {
            log,
            ros,
            out,
            mcap,
            aiding,
            every_s,
        } => {
            eprintln!(
                "{}",
                tools::replay_any(&log, ros.as_deref(), &out, mcap.as_deref(), aiding, every_s)?
            )
        }
        Cmd::Import { bag, ros, out } => print_json(&tools::import_bag(&bag, &ros, &out)?)?,
        Cmd::Eval {
            scenario,
            log,
            seed,
            runs,
            aiding,
            init,
            deskew,
            json,
        } => {
            let rep = eval::eval(
                scenario.as_deref(),
                log.as_deref(),
                seed,
                runs,
                aiding,
                init,
                deskew,
            )?;
            match json {
                true => print_json(&rep)?,
                false => print!("{}", lidar_ins::eval::table(&rep)),
            }
        }
        Cmd::MapBuild(a) => print_json(&a.run()?)?,
        Cmd::MapCheck(a) => print_json(&a.run()?)?,
        Cmd::MapReport(a) => print_json(&a.run()?)?,
        Cmd::MapImport(a) => a.run()?.iter().try_for_each(print_json)?,
        Cmd::Report {
            scenario,
            seed,
            aiding,
            out,
        } => {
            for f in tools::report(&scenario, seed, aiding, &out)? {
                println!("{}", f.display());
            }
        }
        Cmd::MapExport(a) => eprintln!("{}", a.run()?),
        Cmd::Extract { log, json } => {
            let s = tools::extract(&log, |s| match json {
                true => println!("{}", serde_json::to_string(s).unwrap_or_default()),
                false => println!("{s}"),
            })?;
            eprintln!(
                "{} scans, {} of unconfigured sensors skipped",
                s.scans, s.unknown_sensor
            );
        }
        Cmd::Bench(b) => print_json(&b.run()?)?,
    }
    Ok(())
}
