//! One SUMO run per batch of logs ([`run_traffic`]): the demand jobs in parallel, then up
//! to three attempts with SDV routes until every SDV stays through the recording, and the
//! result ([`TrafficRun`]) that reads the recorded FCD back.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::config::TrafficConfig;
use super::demand::{departure_period, filter_persons, fmt_s, random_trips, vehicle_types, vtypes_xml};
use super::network::PreparedNetwork;
use super::parking::{blockers, blockers_xml, double_parking, parked_vehicles, parking_xml};
use super::routes::{
    read_routes, route_prefix, sdv_candidates, sdv_groups, sdv_id_of, sdv_routes_xml, write_routes,
    RouteProximity, Routed,
};
use super::stats::net_stats;
use super::tools::{command_line, run, SumoTools};
use super::{io_err, write_file, Result, SumoError, BICYCLE_PREFIX, PERSON_PREFIX, VEHICLE_PREFIX};
use crate::sim::fcd::{read_fcd, ActorType, FcdError, FcdFrame, FcdOptions};
use crate::sim::net::{point_at, read_net};

/// The result of one SUMO run.
#[derive(Clone, Debug, PartialEq)]
pub struct TrafficRun {
    pub fcd_file: PathBuf,
    pub sdv_id: String,
    /// Size and class by SUMO type id (the types of `vtypes.add.xml` and SUMO's defaults).
    pub vehicle_types: BTreeMap<String, ActorType>,
    pub sumo_version: String,
    /// The record window: FCD time steps in `[begin_s, end_s]` every `step_s`.
    pub begin_s: f64,
    pub end_s: f64,
    pub step_s: f64,
    pub network: String,
    /// The SDV's route (SUMO edge ids).
    pub sdv_route: Vec<String>,
    /// Every SDV that is in every recorded step (the first is `sdv_id`), with its route.
    /// SDVs that left the network or were inserted late are not listed.
    pub sdvs: Vec<(String, Vec<String>)>,
    /// Vehicles parked at the kerb (ids `parked<N>`) and vans stopping ahead of the SDV
    /// (ids `blocker<N>`).
    pub parked_vehicles: usize,
    pub blockers: usize,
    /// SDV routes tried until one kept the SDV in every recorded step.
    pub attempts: u32,
}

impl TrafficRun {
    /// Reads the recorded frames.
    pub fn frames(&self) -> std::result::Result<Vec<FcdFrame>, FcdError> {
        self.frames_of(&self.sdv_id)
    }

    /// Reads the recorded frames with `sdv_id` as the SDV. With several SDVs in a run the
    /// frames hold everything near any of them; the caller keeps what is near its own.
    pub fn frames_of(&self, sdv_id: &str) -> std::result::Result<Vec<FcdFrame>, FcdError> {
        read_fcd(
            &self.fcd_file,
            &FcdOptions { begin_s: self.begin_s, end_s: self.end_s, sdv_id, types: &self.vehicle_types },
        )
    }
}

/// A randomTrips job's result; a panicked worker becomes an error.
fn join_worker<T>(h: std::thread::ScopedJoinHandle<'_, Result<T>>) -> Result<T> {
    h.join().unwrap_or_else(|_| Err(SumoError::Config("a randomTrips worker thread panicked".into())))
}

/// Runs one traffic simulation on `net` and records FCD around the SDV.
///
/// The SDV gets a long route from randomTrips (via intermediate waypoints on small
/// networks) and departs `sdv_depart_lead_s` before the recording starts; if it is not in
/// every recorded step (late insertion, early arrival, teleport), the run is repeated with
/// the next candidate route, up to three times (`attempts.txt` in the work directory says
/// why). The randomTrips jobs (SDV, vehicles, bicycles, persons) run in parallel.
pub fn run_traffic(
    tools: &SumoTools,
    net: &PreparedNetwork,
    cfg: &TrafficConfig,
    workdir: &Path,
) -> Result<TrafficRun> {
    cfg.validate()?;
    let clock = std::time::Instant::now();
    let mut timings = String::new();
    let mut lap = |what: &str| {
        let _ = writeln!(timings, "{:8.2} s  {what}", clock.elapsed().as_secs_f64());
    };
    std::fs::create_dir_all(workdir).map_err(io_err(workdir))?;
    let workdir = &std::fs::canonicalize(workdir).map_err(io_err(workdir))?;
    let net_file = std::fs::canonicalize(&net.net_file).map_err(io_err(&net.net_file))?;
    let sumo_net = read_net(&net_file)?;
    lap("read network");
    let stats = net_stats(&sumo_net);
    if stats.vehicle_lane_km <= 0.0 {
        return Err(SumoError::Output { path: net_file, message: "the network has no vehicle lanes".into() });
    }
    write_file(&workdir.join("vtypes.add.xml"), &vtypes_xml(cfg))?;

    let begin_s = cfg.warmup_s;
    let end_s = cfg.warmup_s + cfg.record_s;
    let sim_end = end_s + cfg.step_s;
    let depart = (cfg.warmup_s - cfg.sdv_depart_lead_s).max(0.0);
    // How far along its route the SDV can get by the end of the recording.
    let sdv_reach = cfg.sdv_max_speed * (end_s - depart) + 50.0;

    // Background traffic departs all over the network (more on long, multi-lane edges)
    // at random positions along the first and last edge. The departure rate fills the
    // network to the target density by the end of the warm-up (or of a typical trip).
    let trip_len = (0.5 * stats.diagonal).max(300.0) * 1.3;
    let trip_s = trip_len / (0.55 * stats.mean_speed).max(3.0);
    let fill_s = cfg.warmup_s.min(trip_s).max(20.0);
    let common = |period: f64| -> Vec<String> {
        let mut v: Vec<String> = ["-b", "0", "-e"].map(String::from).to_vec();
        v.push(fmt_s(sim_end));
        v.extend(["-p".to_string(), format!("{period:.4}")]);
        v.extend(
            ["--random-departpos", "--random-arrivalpos", "--threads", "1", "--min-distance"]
                .map(String::from),
        );
        v.push(fmt_s((0.25 * stats.diagonal).min(300.0)));
        v
    };
    let vehicle_period = cfg
        .vehicle_period_s
        .or_else(|| departure_period(cfg.vehicle_density_per_km, stats.vehicle_lane_km, fill_s));
    let bike_period =
        departure_period(cfg.bicycle_density_per_km, stats.vehicle_lane_km, cfg.warmup_s.max(20.0));
    let ped_period = cfg.pedestrian_period_s.or_else(|| {
        departure_period(cfg.pedestrian_density_per_km, stats.sidewalk_km, cfg.warmup_s.max(20.0))
    });

    let vehicles_job = || -> Result<Vec<Routed>> {
        let Some(p) = vehicle_period else { return Ok(Vec::new()) };
        let mut extra = common(p);
        extra.extend(
            ["--vclass", "passenger", "-l", "-L", "--fringe-factor", "3", "--remove-loops"].map(String::from),
        );
        extra.extend(["-t".to_string(), r#"type="traffic" departLane="best" departSpeed="max""#.to_string()]);
        let out = "vehicles.duarouter.rou.xml";
        random_trips(
            tools,
            workdir,
            &net_file,
            cfg.sub_seed("vehicles"),
            VEHICLE_PREFIX,
            "vehicles.trips.xml",
            Some(out),
            &extra,
        )?;
        read_routes(&workdir.join(out))
    };
    let bikes_job = || -> Result<Vec<Routed>> {
        let Some(p) = bike_period else { return Ok(Vec::new()) };
        let mut extra = common(p);
        extra.extend(["--vclass", "bicycle", "-t", r#"type="bike" departLane="best""#].map(String::from));
        let out = "bicycles.duarouter.rou.xml";
        random_trips(
            tools,
            workdir,
            &net_file,
            cfg.sub_seed("bicycles"),
            BICYCLE_PREFIX,
            "bicycles.trips.xml",
            Some(out),
            &extra,
        )?;
        read_routes(&workdir.join(out))
    };
    let persons_job = || -> Result<bool> {
        let Some(p) = ped_period else { return Ok(false) };
        let mut extra = common(p);
        // No validation: routing thousands of walks through duarouter takes longer than
        // the simulation; SUMO drops the few unroutable ones (--ignore-route-errors).
        extra.extend(["--pedestrians", "--no-validate", "-t", r#"type="ped""#].map(String::from));
        random_trips(
            tools,
            workdir,
            &net_file,
            cfg.sub_seed("persons"),
            PERSON_PREFIX,
            "persons.all.rou.xml",
            None,
            &extra,
        )?;
        Ok(true)
    };
    let sdv_job = || sdv_candidates(tools, workdir, &net_file, &stats, cfg, depart);
    let (candidates, vehicles, bikes, have_persons) = std::thread::scope(|s| {
        let v = s.spawn(vehicles_job);
        let b = s.spawn(bikes_job);
        let p = s.spawn(persons_job);
        let c = sdv_job();
        let (v, b, p) = (join_worker(v), join_worker(b), join_worker(p));
        Ok::<_, SumoError>((c?, v?, b?, p?))
    })?;
    lap("randomTrips (SDV, vehicles, bicycles, persons)");

    let groups = sdv_groups(&candidates, cfg.sdv_count, 3);
    let avoid: BTreeSet<String> = groups.iter().flatten().flat_map(|r| r.iter().take(2).cloned()).collect();
    let stops = double_parking(&stats, &vehicles, cfg, &avoid);
    let mut route_files =
        vec!["sdv.rou.xml", "vehicles.rou.xml", "bicycles.rou.xml", "parked.rou.xml", "blockers.rou.xml"];
    if have_persons {
        route_files.push("persons.rou.xml");
    }

    let types = vehicle_types();
    let fcd_file = workdir.join("fcd.xml");
    let expected_frames = (cfg.record_s / cfg.step_s).round() as usize + 1;
    let mut report = String::new();
    for (attempt, group) in groups.iter().enumerate() {
        let ids: Vec<String> = (0..group.len()).map(sdv_id_of).collect();
        write_file(&workdir.join("sdv.rou.xml"), &sdv_routes_xml(&ids, group, depart))?;
        let reachable: Vec<String> =
            group.iter().flat_map(|r| route_prefix(&stats, r, sdv_reach).iter().cloned()).collect();
        let reachable = &reachable[..];
        let parked = parked_vehicles(&stats, reachable, cfg);
        let (parking_add, parked_rou) = parking_xml(&parked);
        write_file(&workdir.join("parking.add.xml"), &parking_add)?;
        write_file(&workdir.join("parked.rou.xml"), &parked_rou)?;
        let mut vans = Vec::new();
        for route in group {
            vans.extend(blockers(&stats, route, cfg, depart, vans.len()));
        }
        write_file(&workdir.join("blockers.rou.xml"), &blockers_xml(&vans))?;
        // Vehicles whose routes never come near the part of the route the SDV can reach
        // cannot be recorded and only cost simulation time (on large networks most of them).
        let near = RouteProximity::new(&stats, reachable, 100.0);
        let edge_near: Vec<bool> = stats
            .edges
            .iter()
            .map(|e| {
                let mid = point_at(&e.shape, e.length / 2.0);
                near.within(mid, cfg.fcd_radius_m + 150.0 + e.length / 2.0)
            })
            .collect();
        let passes_near =
            |v: &&Routed| v.edges.iter().any(|e| stats.by_id.get(e).is_none_or(|&k| edge_near[k]));
        let kept: Vec<Routed> = vehicles.iter().filter(passes_near).cloned().collect();
        write_routes(&workdir.join("vehicles.rou.xml"), &kept, &stops)?;
        let kept: Vec<Routed> = bikes.iter().filter(passes_near).cloned().collect();
        write_routes(&workdir.join("bicycles.rou.xml"), &kept, &HashMap::new())?;
        if have_persons {
            // People who cannot walk (at 2 m/s at most) into the recording radius before
            // the recording ends only cost simulation time.
            filter_persons(
                &workdir.join("persons.all.rou.xml"),
                &workdir.join("persons.rou.xml"),
                |edge, t| {
                    let reach = cfg.fcd_radius_m + 2.0 * (end_s - t).max(0.0) + 20.0;
                    stats.by_id.get(edge).is_none_or(|&k| {
                        let e = &stats.edges[k];
                        let mid = point_at(&e.shape, e.length / 2.0);
                        near.within(mid, reach + e.length / 2.0)
                    })
                },
            )?;
        }

        let mut c = tools.command(&tools.sumo, workdir);
        c.arg("-n").arg(&net_file);
        c.args(["-a", "vtypes.add.xml,parking.add.xml", "-r", &route_files.join(",")]);
        c.args(["--seed", &cfg.sub_seed("sumo").to_string()]);
        c.args(["--step-length", &format!("{}", cfg.step_s), "-b", "0", "-e", &format!("{sim_end:.3}")]);
        c.args(["--fcd-output", "fcd.xml", "--device.fcd.explicit", &ids.join(",")]);
        c.args([
            "--device.fcd.radius",
            &fmt_s(cfg.fcd_radius_m),
            "--device.fcd.begin",
            &format!("{begin_s:.3}"),
        ]);
        // Persons get no FCD device of their own, so only those near the SDV are written.
        c.args(["--person-device.fcd.probability", "0"]);
        c.args(["--lanechange.duration", &fmt_s(cfg.lanechange_duration_s)]);
        c.args(["--time-to-teleport", &fmt_s(cfg.time_to_teleport_s), "--max-depart-delay", "120"]);
        // Drivers waiting at a give-way line grow impatient within 30 s (SUMO's default is
        // 300 s) and force their way into busy main roads, as people do, instead of
        // standing through the whole recording.
        c.args(["--time-to-impatience", "30"]);
        c.args([
            "--ignore-route-errors",
            "--no-step-log",
            "--duration-log.disable",
            "--xml-validation",
            "never",
        ]);
        c.args(["--error-log", "sumo-warnings.log"]);
        lap("route files");
        let _ = std::fs::write(workdir.join("sumo.cmd"), command_line(&c));
        run(c, "sumo")?;
        lap("sumo");

        let frames = read_fcd(&fcd_file, &FcdOptions { begin_s, end_s, sdv_id: &ids[0], types: &types })?;
        let present = |id: &str| frames.iter().filter(|f| f.actors.iter().any(|a| a.track_id == id)).count();
        let complete: Vec<(String, Vec<String>)> = ids
            .iter()
            .zip(group)
            .filter(|(id, _)| frames.len() == expected_frames && present(id) == expected_frames)
            .map(|(id, r)| (id.clone(), (*r).clone()))
            .collect();
        let with_sdv: Vec<f64> =
            frames.iter().filter(|f| f.actors.iter().any(|a| a.is_sdv)).map(|f| f.time_s).collect();
        lap("check FCD");
        if let Some((first_id, route)) = complete.first().cloned() {
            let _ = std::fs::write(workdir.join("attempts.txt"), &report);
            let _ = std::fs::write(workdir.join("timings.txt"), &timings);
            return Ok(TrafficRun {
                fcd_file,
                sdv_id: first_id,
                sdvs: complete,
                vehicle_types: types,
                sumo_version: tools.version.clone(),
                begin_s,
                end_s,
                step_s: cfg.step_s,
                network: net.name.clone(),
                sdv_route: route.clone(),
                parked_vehicles: parked.len(),
                blockers: vans.len(),
                attempts: attempt as u32 + 1,
            });
        }
        let seen = match (with_sdv.first(), with_sdv.last()) {
            (Some(a), Some(b)) => format!("was there only from {a:.1} s to {b:.1} s"),
            _ => "never entered it (its first edge stayed full, or it left before)".to_string(),
        };
        let _ = write!(
            report,
            "{}attempt {}: {} of {expected_frames} steps recorded, the SDV {seen}",
            if attempt == 0 { "" } else { "; " },
            attempt + 1,
            frames.len(),
        );
        let _ = std::fs::rename(
            workdir.join("sumo-warnings.log"),
            workdir.join(format!("sumo-warnings.attempt{attempt}.log")),
        );
    }
    let _ = std::fs::write(workdir.join("attempts.txt"), &report);
    Err(SumoError::NoSdvRoute {
        network: net.name.clone(),
        message: format!(
            "no SDV stayed in the simulation through the recording ({begin_s:.1} s to {end_s:.1} s): {report}"
        ),
    })
}
